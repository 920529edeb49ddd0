"""The processes of a training job: where this one sits (torchrun ranks), the collectives the loop needs, and every
rank's RNG streams, saved and restored so a resumed run draws exactly what the uninterrupted one would have."""
from __future__ import annotations

import os
import random
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    """Where this process sits in the job."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: str) -> DistInfo:
    """Initialise torch.distributed from torchrun's environment (no-op for a single process)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    dev = torch.device(f"cuda:{local}" if use_cuda else "cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo", rank=rank, world_size=world)
    return DistInfo(rank, world, local, dev)


def set_threads(requested: int, local_world: int) -> int:
    """Torch CPU threads per process: `requested`, or the cores split evenly across local processes."""
    n = requested or max(1, (os.cpu_count() or 1) // max(1, local_world))
    torch.set_num_threads(n)
    return n


def barrier(info: DistInfo) -> None:
    """Wait for every rank (no-op for a single process)."""
    if info.world_size > 1:
        dist.barrier()


def agree(flag: bool, info: DistInfo) -> bool:
    """True on every rank if any rank raised the flag."""
    return most_over_ranks([1.0 if flag else 0.0], info)[0] > 0


def most_over_ranks(values: list[float], info: DistInfo) -> list[float]:
    """Each value's maximum over the ranks."""
    if info.world_size == 1:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=info.device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return t.tolist()


def mean_logs(logs: dict[str, float], info: DistInfo) -> dict[str, float]:
    """The mean of each logged scalar over the ranks."""
    if info.world_size == 1 or not logs:
        return logs
    keys = sorted(logs)
    t = torch.tensor([logs[k] for k in keys], dtype=torch.float64, device=info.device)
    dist.all_reduce(t)
    return {k: float(v) / info.world_size for k, v in zip(keys, t.tolist())}


def rng_state() -> dict:
    """Every RNG stream this process draws from."""
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """Restore the streams saved by `rng_state`."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(tuple(state["numpy"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def seed_process(seed: int, rank: int) -> None:
    """Per-rank streams, so ranks draw different flow times and noise."""
    s = seed * 1000 + rank
    torch.manual_seed(s)
    np.random.seed(s % (2**32))
    random.seed(s)


def gather_rng_states(info: DistInfo) -> list[dict]:
    """All ranks' RNG states (rank order) on every rank."""
    mine = rng_state()
    if info.world_size == 1:
        return [mine]
    out: list = [None] * info.world_size
    dist.all_gather_object(out, mine)
    return out


def pack_rng(state: dict) -> dict:
    """RNG state in types `torch.load(weights_only=True)` accepts (numpy's key array -> tensor)."""
    name, keys, pos, has_gauss, cached = state["numpy"]
    out = dict(state)
    out["numpy"] = [name, torch.from_numpy(np.asarray(keys, dtype=np.int64)), int(pos), int(has_gauss), float(cached)]
    return out


def unpack_rng(state: dict) -> dict:
    """Inverse of `pack_rng`: the state `set_rng_state` takes."""
    name, keys, pos, has_gauss, cached = state["numpy"]
    out = dict(state)
    out["numpy"] = (name, keys.numpy().astype(np.uint32), pos, has_gauss, cached)
    return out
