"""p_4d(s) at start, middle and end, and the Bernoulli draw."""

import pytest
import torch

from meco_policy.errors import ConfigError
from meco_policy.model.configuration_meco import ReadScheduleConfig
from meco_policy.model.read_schedule import read_prob, sample_read_edge

CFG = ReadScheduleConfig(p_start=1.0, p_end=0.0, decay_steps=1000)


def test_read_prob_start_middle_end():
    assert read_prob(0, CFG) == 1.0
    assert read_prob(500, CFG) == pytest.approx(0.5)
    assert read_prob(250, CFG) == pytest.approx(0.75)
    assert read_prob(1000, CFG) == 0.0
    assert read_prob(10**6, CFG) == 0.0
    custom = ReadScheduleConfig(p_start=0.8, p_end=0.2, decay_steps=10)
    assert read_prob(5, custom) == pytest.approx(0.5) and read_prob(11, custom) == pytest.approx(0.2)


def test_bernoulli_frequency_follows_p():
    g = torch.Generator().manual_seed(0)
    draws = [sample_read_edge(500, CFG, g) for _ in range(4000)]
    assert abs(sum(draws) / len(draws) - 0.5) < 0.03
    assert all(sample_read_edge(0, CFG, g) for _ in range(20))
    assert not any(sample_read_edge(1000, CFG, g) for _ in range(20))


def test_same_generator_seed_gives_same_draws():
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    assert [sample_read_edge(300, CFG, g1) for _ in range(50)] == [sample_read_edge(300, CFG, g2) for _ in range(50)]


def test_negative_step_is_rejected():
    with pytest.raises(ConfigError, match="step"):
        read_prob(-1, CFG)
