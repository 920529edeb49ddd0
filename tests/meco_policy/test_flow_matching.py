"""Flow-matching schedule, targets and the Euler sampler."""

import torch

from meco_policy.model.configuration_meco import FlowMatchingConfig
from meco_policy.model.flow_matching import FlowMatching, shift_time


def test_interpolation_and_target_follow_the_paper():
    y, eps = torch.tensor([[2.0, -1.0]]), torch.tensor([[0.5, 0.5]])
    r = torch.tensor([0.25])
    torch.testing.assert_close(FlowMatching.interpolate(y, eps, r), 0.75 * y + 0.25 * eps)
    torch.testing.assert_close(FlowMatching.target(y, eps), eps - y)


def test_train_grid_has_1000_shifted_times_biased_to_noise():
    fm = FlowMatching(FlowMatchingConfig())
    assert fm.train_sigmas.shape == (1000,)
    assert torch.all(fm.train_sigmas[1:] > fm.train_sigmas[:-1]) and fm.train_sigmas[-1] == 1.0
    # shift 5: the median time is 5 * 0.5 / 3 = 0.833
    assert abs(float(fm.train_sigmas.median()) - 5 * 0.5 / 3) < 0.01
    r = fm.sample_times(4096, torch.device("cpu"), torch.Generator().manual_seed(0))
    assert 0.0 < float(r.min()) and float(r.max()) <= 1.0 and float(r.mean()) > 0.6


def test_euler_with_exact_velocity_recovers_clean_sample():
    fm = FlowMatching(FlowMatchingConfig(num_inference_steps=10))
    y, eps = torch.randn(3, 4), torch.randn(3, 4)
    sigmas = fm.inference_sigmas()
    assert sigmas.shape == (11,) and sigmas[0] == 1.0 and sigmas[-1] == 0.0
    x = eps.clone()
    for r, r_next in zip(sigmas[:-1].tolist(), sigmas[1:].tolist()):
        x = fm.euler_step(x, FlowMatching.target(y, eps), r, r_next)  # straight path: exact
    torch.testing.assert_close(x, y)


def test_shift_fixes_endpoints():
    t = torch.tensor([0.0, 1.0])
    torch.testing.assert_close(shift_time(t, 5.0), t)
