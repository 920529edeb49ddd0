"""Word-hash tokenizer and pooled language embedding."""

import pytest
import torch

from meco_policy.errors import ShapeError
from meco_policy.model.configuration_meco import LanguageConfig
from meco_policy.model.language import LanguageEncoder, WordHashTokenizer


def test_tokenizer_is_deterministic_case_insensitive_and_padded():
    tok = WordHashTokenizer(LanguageConfig(vocab_size=512, max_tokens=6))
    a = tok.encode("Stack the red cube")
    assert a.dtype == torch.int64 and a.shape == (6,)
    assert torch.equal(a, tok.encode("stack THE red cube!"))
    assert (a[:4] >= 2).all() and (a[:4] < 512).all() and (a[4:] == 0).all()
    assert not torch.equal(a, tok.encode("stack the blue cube"))
    assert tok.encode_batch(["a b c d e f g h"]).shape == (1, 6)


def test_encoder_pools_ignoring_padding_and_checks_dtype():
    torch.manual_seed(0)
    enc = LanguageEncoder(LanguageConfig(vocab_size=64, max_tokens=4, embed_dim=8), cond_dim=16)
    ids = torch.tensor([[5, 6, 0, 0], [5, 6, 0, 0], [7, 0, 0, 0]])
    out = enc(ids)
    assert out.shape == (3, 16)
    torch.testing.assert_close(out[0], out[1])
    padded_more = enc(torch.tensor([[5, 6, 0, 0]]))
    torch.testing.assert_close(padded_more[0], out[0])
    assert not torch.allclose(out[0], out[2])
    with pytest.raises(ShapeError, match="int64"):
        enc(ids.to(torch.int32))
