"""MECo-WAM by behaviour: the mask proven by perturbation, deploy-graph equality, parameter counts, overfitting."""

import dataclasses
import time

import pytest
import torch

from meco_policy.errors import ShapeError
from meco_policy.model.configuration_meco import MecoConfig
from meco_policy.model.modeling_meco import MecoWAM, TrainBatch, build_model
from meco_policy.model.network import NetworkInputs

B = 2


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    # These models are tiny: one thread avoids OpenMP overhead and contention with other jobs on 2 cores.
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _inputs(model: MecoWAM, seed: int = 0) -> NetworkInputs:
    g = torch.Generator().manual_seed(seed)
    c = model.config
    f, n = 1 + len(c.slots.keyframes), c.tokens_per_frame
    geo = torch.randn(B, f, n, c.teacher.geometry_dim, generator=g) if model.network.include_geo else None
    return NetworkInputs(video=torch.randn(B, f, n, c.latent_token_dim, generator=g),
                         state=torch.randn(B, c.anchor_dim, generator=g),
                         actions=torch.randn(B, c.slots.horizon, c.slots.action_dim, generator=g),
                         instruction_ids=torch.randint(2, 100, (B, 8), generator=g),
                         r=torch.tensor([0.3, 0.8]), geometry=geo)


def _batch(config: MecoConfig, batch: int = B, seed: int = 0) -> TrainBatch:
    g = torch.Generator().manual_seed(seed)
    f, n = 1 + len(config.slots.keyframes), config.tokens_per_frame
    return TrainBatch(video_latents=torch.randn(batch, f, n, config.latent_token_dim, generator=g),
                      geometry_tokens=torch.randn(batch, f, n, config.teacher.geometry_dim, generator=g),
                      geometry_valid=torch.rand(batch, f, n, generator=g) > 0.1,
                      state=torch.randn(batch, config.anchor_dim, generator=g),
                      actions=torch.randn(batch, 32, 7, generator=g),
                      instruction_ids=torch.randint(2, 100, (batch, 8), generator=g))


@pytest.fixture(scope="module")
def meco():
    torch.manual_seed(0)
    return build_model("tiny", "meco").eval()


def _run(model, inputs, read_edge):
    with torch.no_grad():
        return model.network.denoise(inputs, read_edge)


def _same(a, b):
    torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)


def _differs(a, b):
    assert (a - b).abs().max() > 1e-4


def _perturb_video_slots(inputs, first, last):
    video = inputs.video.clone()
    video[:, first:last + 1] += 2.0 * torch.randn_like(video[:, first:last + 1])
    return NetworkInputs(**{**inputs.__dict__, "video": video})


def _perturb_geo_slots(inputs, first, last):
    geo = inputs.geometry.clone()
    geo[:, first:last + 1] += 2.0 * torch.randn_like(geo[:, first:last + 1])
    return NetworkInputs(**{**inputs.__dict__, "geometry": geo})


@pytest.mark.parametrize("read_edge", [False, True])
def test_noisy_future_video_never_reaches_actions(meco, read_edge):
    x = _inputs(meco)
    base, moved = _run(meco, x, read_edge), _run(meco, _perturb_video_slots(x, 1, 3), read_edge)
    _same(moved.action_velocity, base.action_velocity)
    _differs(moved.video_velocity, base.video_velocity)  # the perturbation is real
    _differs(moved.geo_velocity, base.geo_velocity)  # future 4D reads video (config default)


@pytest.mark.parametrize("read_edge", [False, True])
def test_future_4d_slots_never_reach_video_or_actions(meco, read_edge):
    x = _inputs(meco)
    base, moved = _run(meco, x, read_edge), _run(meco, _perturb_geo_slots(x, 1, 3), read_edge)
    _same(moved.action_velocity, base.action_velocity)
    _same(moved.video_velocity, base.video_velocity)
    _differs(moved.geo_velocity, base.geo_velocity)


def test_g0_reaches_video_and_actions_only_through_the_read_edge(meco):
    x = _inputs(meco)
    moved_x = _perturb_geo_slots(x, 0, 0)
    off, off_moved = _run(meco, x, False), _run(meco, moved_x, False)
    _same(off_moved.action_velocity, off.action_velocity)
    _same(off_moved.video_velocity, off.video_velocity)
    on, on_moved = _run(meco, x, True), _run(meco, moved_x, True)
    _differs(on_moved.action_velocity, on.action_velocity)
    _differs(on_moved.video_velocity, on.video_velocity)


def _anchor_outputs(out, n_patch):
    return {"f0": out.tokens["video"][:, :n_patch], "a0": out.tokens["action"][:, :1],
            "g0": out.tokens["geo"][:, :n_patch]}


@pytest.mark.parametrize("read_edge", [False, True])
def test_each_anchor_depends_only_on_itself(meco, read_edge):
    n = meco.config.tokens_per_frame
    x = _inputs(meco)
    base = _anchor_outputs(_run(meco, x, read_edge), n)
    g = torch.Generator().manual_seed(5)
    noise = lambda t: t + torch.randn(t.shape, generator=g)  # noqa: E731
    everything_else = NetworkInputs(
        video=torch.cat([x.video[:, :1], noise(x.video[:, 1:])], 1), state=x.state,
        actions=noise(x.actions), instruction_ids=x.instruction_ids, r=x.r.flip(0),
        geometry=torch.cat([x.geometry[:, :1], noise(x.geometry[:, 1:])], 1))
    moved = _anchor_outputs(_run(meco, everything_else, read_edge), n)
    for name in base:
        _same(moved[name], base[name])
    # ...and each anchor does respond to its own input, but not to the other anchors.
    own = {"f0": _perturb_video_slots(x, 0, 0), "g0": _perturb_geo_slots(x, 0, 0),
           "a0": NetworkInputs(**{**x.__dict__, "state": noise(x.state)})}
    for name, perturbed in own.items():
        out = _anchor_outputs(_run(meco, perturbed, read_edge), n)
        for other in base:
            (_differs if other == name else _same)(out[other], base[other])


def test_actions_do_read_f0_and_the_state_anchor(meco):
    x = _inputs(meco)
    base = _run(meco, x, False)
    _differs(_run(meco, _perturb_video_slots(x, 0, 0), False).action_velocity, base.action_velocity)
    _differs(_run(meco, NetworkInputs(**{**x.__dict__, "state": x.state + 1}), False).action_velocity,
             base.action_velocity)


def test_deployed_velocity_equals_training_velocity_with_read_edge_off(meco):
    x = _inputs(meco)
    train = _run(meco, x, False)
    deployed = meco.deploy()
    with torch.no_grad():
        cache = deployed.prefill(x.video[:, 0], x.state, x.instruction_ids)
        cached = deployed.action_velocity(cache, x.actions, x.r)
        uncached = deployed.action_velocity_uncached(x.video[:, 0], x.state, x.instruction_ids, x.actions, x.r)
        video = deployed.video_velocity(cache, x.video[:, 1:], x.r)
    torch.testing.assert_close(cached, train.action_velocity, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(uncached, train.action_velocity, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(video, train.video_velocity, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("read_edge", [False, True])
def test_extra_action_draws_see_what_the_joint_pass_sees(meco, read_edge):
    # The extra draws of flow.action_samples reuse the joint pass's anchor K/V: the same noisy actions and r
    # through them give the joint pass's action velocity, with the g0 read edge on or off.
    x = _inputs(meco)
    with torch.no_grad():
        joint = meco.network.denoise(x, read_edge, return_kv=True)
        context = meco.network.action_context(joint.kv, read_edge)
        again = meco.network.action_velocity_from_context(context, x.actions, x.r, joint.language)
    torch.testing.assert_close(again, joint.action_velocity, rtol=1e-5, atol=1e-5)
    g0 = meco.layout.slot("g0")
    assert context[0][0].shape[2] == meco.config.tokens_per_frame + 1 + (g0.num_tokens if read_edge else 0)


def test_action_only_windows_run_the_joint_pass_action_path(meco):
    # With the read edge off, the action-only path (f0 and a0 alone, then the chunk) gives the joint pass's
    # action velocity for the same window, noisy actions and r: the windows train the graph that is deployed.
    x = _inputs(meco)
    batch = TrainBatch(video_latents=x.video, geometry_tokens=x.geometry, geometry_valid=None, state=x.state,
                       actions=x.actions, instruction_ids=x.instruction_ids)
    with torch.no_grad():
        joint = meco.network.denoise(x, False)
        only = meco.action_only_velocity(batch, x.actions, x.r)
        perturbed = x.video.clone()
        perturbed[:, 1:] += 1.0  # future video: the action-only path never reads it
        same = meco.action_only_velocity(dataclasses.replace(batch, video_latents=perturbed), x.actions, x.r)
        perturbed[:, :1] += 1.0  # f0: it does
        moved = meco.action_only_velocity(dataclasses.replace(batch, video_latents=perturbed), x.actions, x.r)
    torch.testing.assert_close(only, joint.action_velocity, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(same, only)
    assert not torch.allclose(moved, only, atol=1e-4)


def test_action_only_windows_join_the_action_loss_and_leave_the_joint_terms():
    torch.manual_seed(0)
    model = build_model("tiny", "fastwam")
    joint, extra = _batch(model.config, batch=2, seed=0), _batch(model.config, batch=3, seed=1)
    both = TrainBatch(**{f.name: None if getattr(joint, f.name) is None
                         else torch.cat([getattr(joint, f.name), getattr(extra, f.name)])
                         for f in dataclasses.fields(TrainBatch)})
    plain = model(joint, generator=torch.Generator().manual_seed(7))
    mixed = model(both, generator=torch.Generator().manual_seed(7), action_only=3)
    # Same generator: the joint pass draws the same r and noise first, so the video loss is that of `joint`.
    torch.testing.assert_close(mixed.components["loss_video"], plain.components["loss_video"])
    assert not torch.allclose(mixed.components["loss_action"], plain.components["loss_action"])
    for bad in (-1, 5):
        with pytest.raises(ShapeError, match="action_only"):
            model(both, action_only=bad)


def test_action_samples_add_draws_to_the_action_loss_only():
    torch.manual_seed(0)
    one = build_model("tiny", "fastwam")
    three = build_model("tiny", "fastwam", flow={"action_samples": 3})
    three.load_state_dict(one.state_dict())
    batch = _batch(one.config)
    outs = [m(batch, generator=torch.Generator().manual_seed(7)) for m in (one, three)]
    # Same generator: the joint pass draws the same r and noise first, so the video loss is unchanged.
    torch.testing.assert_close(outs[1].components["loss_video"], outs[0].components["loss_video"])
    assert not torch.allclose(outs[1].components["loss_action"], outs[0].components["loss_action"])
    outs[1].loss.backward()
    assert three.network.action_in.weight.grad.abs().sum() > 0
    with pytest.raises(Exception, match="action_samples"):
        MecoConfig.create("tiny", "fastwam", flow={"action_samples": 0})


def test_action_flow_time_conditions_the_actions_only(meco):
    import dataclasses

    x = _inputs(meco)
    base = _run(meco, x, False)
    _same(_run(meco, dataclasses.replace(x, r_action=x.r), False).action_velocity, base.action_velocity)
    other = _run(meco, dataclasses.replace(x, r_action=torch.tensor([0.05, 0.5])), False)
    _same(other.video_velocity, base.video_velocity)
    assert not torch.allclose(other.action_velocity, base.action_velocity)


def test_action_shift_moves_the_action_times_and_the_sampler():
    model = build_model("tiny", "fastwam", flow={"action_shift": 1.0})
    assert model.flow.shift == 5.0 and model.action_flow.shift == 1.0
    r = model.action_flow.sample_times(4000, torch.device("cpu"), torch.Generator().manual_seed(0))
    assert abs(float(r.mean()) - 0.5) < 0.03  # unshifted: uniform on (0, 1]
    assert float(model.flow.sample_times(4000, torch.device("cpu"), torch.Generator().manual_seed(0)).mean()) > 0.7
    deployed = model.deploy()
    torch.testing.assert_close(deployed.action_flow.inference_sigmas(4), torch.tensor([1.0, 0.75, 0.5, 0.25, 0.0]))
    out = model(_batch(model.config), generator=torch.Generator().manual_seed(3))
    assert torch.isfinite(out.loss)
    with pytest.raises(Exception, match="action_shift"):
        MecoConfig.create("tiny", "fastwam", flow={"action_shift": 0.0})


def test_cached_and_uncached_chunks_agree_and_accept_latent_maps(meco):
    deployed = meco.deploy()
    x = _inputs(meco)
    frame = x.video[:, 0]
    cached = deployed.predict_actions(frame, x.state, x.instruction_ids, generator=torch.Generator().manual_seed(1))
    uncached = deployed.predict_actions(frame, x.state, x.instruction_ids, use_cache=False,
                                        generator=torch.Generator().manual_seed(1))
    assert cached.shape == (B, 32, 7)
    torch.testing.assert_close(cached, uncached, rtol=1e-4, atol=1e-4)
    from meco_policy.model.tokenizer import unpatchify

    latent_map = unpatchify(frame, meco.config.slots.patch_size, meco.config.latent_shape)
    again = deployed.predict_actions(latent_map, x.state, x.instruction_ids, num_steps=10,
                                     generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(again, cached)


def test_zero_noise_scale_gives_one_chunk_per_observation(meco):
    from meco_policy.model.traced_sampler import TracedActionSampler

    deployed = meco.deploy()
    x = _inputs(meco)
    frame = x.video[:, 0]
    chunks = [deployed.predict_actions(frame, x.state, x.instruction_ids, num_steps=3, noise_scale=0.0,
                                       use_cache=cached, generator=torch.Generator().manual_seed(seed))
              for seed, cached in ((1, True), (2, True), (3, False))]
    for other in chunks[1:]:
        torch.testing.assert_close(other, chunks[0], rtol=1e-4, atol=1e-4)
    traced = TracedActionSampler(deployed)(frame, x.state, x.instruction_ids, num_steps=3, noise_scale=0.0,
                                           generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(traced, chunks[0], rtol=1e-5, atol=1e-5)
    sampled = [deployed.predict_actions(frame, x.state, x.instruction_ids, num_steps=3,
                                        generator=torch.Generator().manual_seed(seed)) for seed in (1, 2)]
    assert not torch.allclose(sampled[0], sampled[1])  # scale 1 still samples


def test_predict_video_and_hidden_states(meco):
    deployed = meco.deploy()
    x = _inputs(meco)
    video = deployed.predict_video(x.video[:, 0], x.instruction_ids, num_steps=3)
    assert video.shape == (B, 3, 16, 72) and torch.isfinite(video).all()
    hidden = deployed.video_hidden_states(x.video[:, 0], x.instruction_ids)
    with torch.no_grad():
        train_hidden = meco.network.denoise(x, False, return_hidden=True).hidden
    assert len(hidden) == meco.config.transformer.num_layers
    for layer, ref in zip(hidden, train_hidden):
        torch.testing.assert_close(layer, ref["video"][:, :16], rtol=1e-5, atol=1e-5)


def _count(module):
    return sum(p.numel() for p in module.parameters())


def test_deployed_parameter_count_equals_fastwam():
    torch.manual_seed(0)
    meco, fastwam = build_model("tiny", "meco"), build_model("tiny", "fastwam")
    deployed = meco.deploy()
    assert _count(deployed) == _count(fastwam) == _count(fastwam.deploy())
    assert _count(meco) > _count(fastwam)
    names = [n for n, _ in deployed.named_parameters()]
    assert not any(".geo" in n or n.startswith("network.geo") for n in names)
    assert not any("distill" in n for n in names)


def test_deploy_is_a_copy(meco):
    deployed = meco.deploy()
    before = deployed.network.action_in.weight.clone()
    with torch.no_grad():
        meco.network.action_in.weight.add_(1.0)
    try:
        torch.testing.assert_close(deployed.network.action_in.weight, before)
    finally:
        with torch.no_grad():
            meco.network.action_in.weight.sub_(1.0)


def test_paper_preset_constructs_on_meta_device():
    config = MecoConfig.create("paper", "meco")
    with torch.device("meta"):
        model = MecoWAM(config)
    geo = sum(p.numel() for n, p in model.named_parameters() if ".geo." in n or "network.geo" in n)
    action = sum(p.numel() for n, p in model.named_parameters() if ".action." in n)
    assert config.transformer.num_layers == len(model.network.mot.layers) == 30
    assert 0.2e9 < geo < 0.6e9 and 0.5e9 < action < 1.2e9


def test_training_forward_reports_all_components_and_respects_variants():
    for variant, expect_geo in [("fastwam", False), ("+4d", False), ("meco", True), ("full-uniform", True)]:
        torch.manual_seed(0)
        model = build_model("tiny", variant)
        out = model(_batch(model.config), step=0, generator=torch.Generator().manual_seed(0))
        c = out.components
        assert torch.isfinite(out.loss) and out.loss.requires_grad
        assert bool(c["loss_geo"] > 0) is expect_geo and bool(c["loss_tem"] > 0) is expect_geo
        assert bool(c["loss_geo_denoise"] > 0) is (variant != "fastwam")
        assert c["read_edge"] == float(variant in ("meco", "full-uniform"))  # p(0) = 1 for read variants


def test_fastwam_accepts_batches_without_geometry_and_meco_rejects_them():
    batch = _batch(MecoConfig.create("tiny", "fastwam"))
    batch.geometry_tokens = batch.geometry_valid = None
    build_model("tiny", "fastwam")(batch)
    with pytest.raises(ShapeError, match="geometry_tokens/geometry_valid"):
        build_model("tiny", "meco")(batch)


def test_batch_shape_errors_name_the_argument():
    model = build_model("tiny", "meco")
    batch = _batch(model.config)
    batch.actions = batch.actions[:, :16]
    with pytest.raises(ShapeError, match=r"actions: expected shape \(2, 32, 7\), got \(2, 16, 7\)"):
        model(batch)


def test_overfits_one_batch():
    torch.manual_seed(0)
    model = build_model("tiny", "meco", transformer={"num_layers": 2, "video_width": 64, "action_width": 64,
                                                     "geo_width": 32, "cond_dim": 64, "time_freq_dim": 64},
                        read={"decay_steps": 10**6})  # p(s) ~ 1: the read edge stays on, one fixed graph
    batch = _batch(model.config, batch=4)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, foreach=True)
    losses, start = [], time.perf_counter()
    for step in range(300):
        # The same generator seed every step: one fixed batch including its noise and flow times.
        out = model(batch, step=step, generator=torch.Generator().manual_seed(0))
        opt.zero_grad(set_to_none=True)
        out.loss.backward()
        opt.step()
        losses.append(float(out.loss.detach()))
        if losses[-1] < losses[0] / 10 and step > 20:
            break
    assert losses[-1] < losses[0] / 10, f"loss {losses[0]:.3f} -> {losses[-1]:.3f} after {step + 1} steps"
    assert time.perf_counter() - start < 30.0


def test_traced_sampler_gives_the_eager_chunk_and_keeps_one_graph_per_shape(meco):
    from meco_policy.model.traced_sampler import TracedActionSampler

    deployed = meco.deploy()
    x = _inputs(meco)
    frame = x.video[:, 0]
    sampler = TracedActionSampler(deployed)
    for steps in (10, 3):
        eager = deployed.predict_actions(frame, x.state, x.instruction_ids, num_steps=steps,
                                         generator=torch.Generator().manual_seed(2))
        traced = sampler(frame, x.state, x.instruction_ids, num_steps=steps, generator=torch.Generator().manual_seed(2))
        torch.testing.assert_close(traced, eager, rtol=1e-5, atol=1e-5)
    # A different observation through the same graph: the trace did not freeze the inputs.
    other = sampler(frame + 1.0, x.state, x.instruction_ids, num_steps=3, generator=torch.Generator().manual_seed(2))
    expected = deployed.predict_actions(frame + 1.0, x.state, x.instruction_ids, num_steps=3,
                                        generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(other, expected, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(other, traced)
    ids = torch.randint(2, meco.config.language.vocab_size, x.instruction_ids.shape, generator=torch.Generator().manual_seed(5))
    worded = sampler(frame, x.state, ids, num_steps=3, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(worded, deployed.predict_actions(frame, x.state, ids, num_steps=3,
                                                                generator=torch.Generator().manual_seed(2)),
                               rtol=1e-5, atol=1e-5)
    assert len(sampler._graphs) == 2
