"""Configuration tree: presets, variants, overrides, JSON round trip and cross-field checks."""

import pytest

from meco_policy.errors import ConfigError
from meco_policy.model.configuration_meco import PRESETS, VARIANT_FLAGS, VARIANTS, MecoConfig


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("variant", VARIANTS)
def test_every_preset_and_variant_round_trips_through_json(preset, variant):
    config = MecoConfig.create(preset, variant)
    again = MecoConfig.from_json(config.to_json())
    assert again == config
    for flag, value in VARIANT_FLAGS[variant].items():
        assert getattr(again.variant, flag) is value


def test_tiny_layout_sizes_match_the_cpu_budget():
    config = MecoConfig.create("tiny", "meco")
    assert config.latent_shape == (8, 12, 12)
    assert config.patch_grid == (4, 4)
    assert config.tokens_per_frame == 16
    assert config.latent_token_dim == 72
    assert config.teacher.geometry_dim == 12


def test_paper_preset_has_the_paper_sizes():
    t = MecoConfig.create("paper", "meco").transformer
    assert (t.num_layers, t.num_heads, t.head_dim, t.action_width, t.geo_width) == (30, 24, 128, 1024, 512)


def test_overrides_nested_dotted_and_section_objects():
    a = MecoConfig.create("tiny", "meco", transformer={"num_layers": 2}, **{"distill.eta": 0.25})
    assert a.transformer.num_layers == 2 and a.distill.eta == 0.25
    b = MecoConfig.create("tiny", "meco", read=a.read.__class__(decay_steps=7))
    assert b.read.decay_steps == 7
    with pytest.raises(ConfigError, match="unknown field"):
        MecoConfig.create("tiny", "meco", transformer={"num_layer": 2})


def test_full_uniform_uses_eta_one_and_meco_uses_configured_eta():
    assert MecoConfig.create("tiny", "full-uniform").eta_effective == 1.0
    assert MecoConfig.create("tiny", "meco", **{"distill.eta": 0.3}).eta_effective == 0.3


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"slots": {"keyframes": [8, 16, 30]}}, "last keyframe must equal horizon"),
        ({"slots": {"keyframes": [16, 8, 32]}}, "must increase"),
        ({"slots": {"patch_size": 5}}, "must divide the latent map"),
        ({"distill": {"keyframes": [1, 4]}}, "indices must lie in 1..3"),
        ({"distill": {"keyframes": [2]}}, "L_tem needs at least two"),
        ({"read": {"p_start": 1.5}}, "probability"),
        ({"teacher": {"kind": "lidar"}}, "teacher.kind"),
        ({"variant": {"geo_expert": False}}, "need geo_expert=True"),
        ({"tokenizer": {"image_hw": [100, 96]}}, "not divisible"),
    ],
)
def test_invalid_combinations_raise_config_error(overrides, message):
    with pytest.raises(ConfigError, match=message):
        MecoConfig.create("tiny", "meco", **overrides)


def test_from_dict_rejects_unknown_keys():
    data = MecoConfig.create("tiny", "meco").to_dict()
    data["slots"]["bogus"] = 1
    with pytest.raises(ConfigError, match="unknown keys"):
        MecoConfig.from_dict(data)
