"""Language conditioning without downloads: a deterministic word-hash tokenizer and a pooled embedding.

Words are lower-cased alphanumeric runs; each maps to a bucket in [2, vocab_size) by a stable hash (blake2b), so
ids do not depend on Python's randomised ``hash`` or on any vocabulary file. Id 0 is padding, id 1 is reserved.
"""

from __future__ import annotations

import hashlib
import re

import torch
from torch import nn

from meco_policy.errors import ShapeError
from meco_policy.model.configuration_meco import LanguageConfig

PAD_ID = 0
_WORD = re.compile(r"[a-z0-9]+")


class WordHashTokenizer:
    """Instruction -> fixed-length int64 ids.

    Args:
        config: Vocabulary size and maximum number of words.
    """

    def __init__(self, config: LanguageConfig) -> None:
        self.vocab_size, self.max_tokens = config.vocab_size, config.max_tokens

    def word_id(self, word: str) -> int:
        """Bucket of one lower-case word, in [2, vocab_size)."""
        digest = hashlib.blake2b(word.encode("utf-8"), digest_size=8).digest()
        return 2 + int.from_bytes(digest, "little") % (self.vocab_size - 2)

    def encode(self, instruction: str) -> torch.Tensor:
        """Tokenise one instruction.

        Returns:
            (max_tokens,) int64 ids, zero-padded; extra words are dropped.
        """
        words = _WORD.findall(instruction.lower())[: self.max_tokens]
        ids = [self.word_id(w) for w in words] + [PAD_ID] * (self.max_tokens - len(words))
        return torch.tensor(ids, dtype=torch.int64)

    def encode_batch(self, instructions: list[str]) -> torch.Tensor:
        """(B, max_tokens) ids for a list of instructions."""
        return torch.stack([self.encode(text) for text in instructions])


class LanguageEncoder(nn.Module):
    """Ids -> one conditioning vector: word embeddings, masked mean pooling, linear projection.

    Args:
        config: Vocabulary and embedding size.
        cond_dim: Output size (the transformer's conditioning width).
    """

    def __init__(self, config: LanguageConfig, cond_dim: int) -> None:
        super().__init__()
        self.embed = nn.Embedding(config.vocab_size, config.embed_dim, padding_idx=PAD_ID)
        self.proj = nn.Sequential(nn.Linear(config.embed_dim, cond_dim), nn.SiLU(), nn.Linear(cond_dim, cond_dim))

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        """(B, L) int64 ids -> (B, cond_dim); an all-padding instruction pools to zeros before projection."""
        if ids.dim() != 2 or ids.dtype != torch.int64:
            raise ShapeError(f"instruction_ids: expected (B, L) int64, got {tuple(ids.shape)} {ids.dtype}")
        present = (ids != PAD_ID).unsqueeze(-1).to(self.embed.weight.dtype)  # (B, L, 1)
        pooled = (self.embed(ids) * present).sum(1) / present.sum(1).clamp_min(1.0)  # (B, embed_dim)
        return self.proj(pooled)
