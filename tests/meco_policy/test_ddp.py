"""Two-process DistributedDataParallel on CPU with gloo: ranks end with identical weights."""
import socket

import pytest
import torch
import torch.multiprocessing as mp

from _policy_fixtures import small_train_config, write_synthetic_dataset


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, dataset: str, out: str, weights: str) -> None:
    import os

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(world))
    import torch.distributed as dist

    from meco_policy.pipeline.training import train

    try:
        result = train(small_train_config(dataset, out, steps=4, ckpt_every=4), quiet=True)
        torch.save({k: v.detach().clone() for k, v in result.model.state_dict().items()}, f"{weights}.{rank}")
    finally:
        dist.destroy_process_group()


@pytest.mark.timeout(180)
def test_two_rank_gloo_training_keeps_weights_identical(tmp_path):
    from meco_policy.pipeline.checkpoint import load_checkpoint
    from meco_policy.pipeline.training import train

    dataset = write_synthetic_dataset(tmp_path / "ds", episodes=4, length=40)
    # Build dataset assets (tokenizer, cache) once in this process; both ranks then just load them.
    init = train(small_train_config(dataset, tmp_path / "single", steps=1), quiet=True)
    mp.spawn(_worker, args=(2, _free_port(), str(dataset), str(tmp_path / "ddp"), str(tmp_path / "w")), nprocs=2)
    w0, w1 = torch.load(tmp_path / "w.0"), torch.load(tmp_path / "w.1")
    for k in w0:
        assert torch.equal(w0[k], w1[k]), k
    saved = load_checkpoint(tmp_path / "ddp").state_dict
    assert all(torch.equal(saved[k], w0[k]) for k in w0)
    start = load_checkpoint(tmp_path / "single").state_dict  # after 1 step; DDP ran 4
    assert any(not torch.equal(start[k], w0[k]) for k in w0), "DDP training did not move the weights"
    assert init.steps_done == 1


def _clock_worker(rank: int, world: int, port: int, out: str) -> None:
    import os

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    import torch.distributed as dist

    from meco_policy.pipeline.distributed import DistInfo, most_over_ranks

    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        info = DistInfo(rank=rank, world_size=world, local_rank=rank, device=torch.device("cpu"))
        # the loop's (stop signal, elapsed seconds): rank 1 was signalled, rank 0's clock is ahead
        torch.save(most_over_ranks([float(rank == 1), 100.0 - rank], info), f"{out}.{rank}")
    finally:
        dist.destroy_process_group()


@pytest.mark.timeout(120)
def test_ranks_agree_on_the_stop_signal_and_the_longest_elapsed_time(tmp_path):
    mp.spawn(_clock_worker, args=(2, _free_port(), str(tmp_path / "c")), nprocs=2)
    assert torch.load(tmp_path / "c.0") == torch.load(tmp_path / "c.1") == [1.0, 100.0]
