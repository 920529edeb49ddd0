"""Distillation losses against values worked out by hand on 2-3 token examples."""

import math

import pytest
import torch

from meco_policy.model.configuration_meco import DistillConfig, LossWeights
from meco_policy.model.losses import (
    RelationalDistillation, action_aware_weights, four_d_loss, geo_loss, normalize_relations, pair_valid_mask,
    pair_weights, relation_change, relation_matrix, tem_loss, token_relevance, total_loss,
)

TRIANGLE = torch.tensor([[0.0, 0.0], [3.0, 4.0], [0.0, 4.0]])  # pairwise distances 5, 4, 3
LINE = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])  # pairwise distances 1, 2, 1


def test_relation_matrix_is_pairwise_distance():
    expected = torch.tensor([[0.0, 5.0, 4.0], [5.0, 0.0, 3.0], [4.0, 3.0, 0.0]])
    torch.testing.assert_close(relation_matrix(TRIANGLE), expected)


def test_relation_matrix_gradient_is_finite_with_duplicate_points():
    x = torch.tensor([[1.0, 2.0], [1.0, 2.0], [0.0, 0.0]], requires_grad=True)
    relation_matrix(x).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_normalisation_divides_by_mean_of_valid_off_diagonal_entries():
    all_valid = pair_valid_mask(torch.tensor([True, True, True]))
    # mean of (5, 4, 3, 5, 4, 3) = 4
    expected = torch.tensor([[0.0, 1.25, 1.0], [1.25, 0.0, 0.75], [1.0, 0.75, 0.0]])
    torch.testing.assert_close(normalize_relations(relation_matrix(TRIANGLE), all_valid, eps=0.0), expected)
    # token 2 invalid: only the (0, 1) pair is left, its relation 5 normalises to 1
    one_pair = pair_valid_mask(torch.tensor([True, True, False]))
    out = normalize_relations(relation_matrix(TRIANGLE), one_pair, eps=0.0)
    torch.testing.assert_close(out, torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]))


def test_relevance_is_softmax_of_cosine_over_tau():
    video = torch.tensor([[1.0, 0.0], [0.0, 2.0], [-3.0, 0.0]])  # cosines with (1, 0): 1, 0, -1
    r = token_relevance(video, torch.tensor([5.0, 0.0]), tau=0.5)
    e = torch.tensor([math.exp(2.0), 1.0, math.exp(-2.0)])
    torch.testing.assert_close(r, e / e.sum())


def test_weights_mix_relevance_with_uniform_prior():
    r = torch.tensor([0.5, 0.25, 0.25])
    torch.testing.assert_close(action_aware_weights(r, eta=0.5), torch.tensor([1.25, 0.875, 0.875]))
    torch.testing.assert_close(action_aware_weights(r, eta=1.0), torch.ones(3))
    torch.testing.assert_close(action_aware_weights(r, eta=0.0), 3 * r)
    torch.testing.assert_close(pair_weights(torch.tensor([4.0, 1.0]))[0, 1], torch.tensor(2.0))


def _normalised(points):
    valid = pair_valid_mask(torch.ones(points.shape[0], dtype=torch.bool))
    return normalize_relations(relation_matrix(points), valid, eps=0.0), valid


def test_geo_loss_by_hand():
    student, valid = _normalised(TRIANGLE)  # 01: 1.25, 02: 1.0, 12: 0.75
    teacher, _ = _normalised(LINE)  # mean 4/3 -> 01: 0.75, 02: 1.5, 12: 0.75
    # |diff|: 01 -> 0.5, 02 -> 0.5, 12 -> 0
    shape = (1, 1, 3, 3)
    uniform = pair_weights(torch.ones(1, 1, 3))
    l_uniform = geo_loss(student.view(shape), teacher.view(shape), uniform, valid.view(shape))
    torch.testing.assert_close(l_uniform, torch.tensor(1.0 / 3.0))
    # token weights (2, 0.5, 0.5): pair weights 01 -> 1, 02 -> 1, 12 -> 0.5; loss = (0.5 + 0.5) / 2.5
    weighted = pair_weights(torch.tensor([2.0, 0.5, 0.5]).view(1, 1, 3))
    l_weighted = geo_loss(student.view(shape), teacher.view(shape), weighted, valid.view(shape))
    torch.testing.assert_close(l_weighted, torch.tensor(0.4))


def test_relation_change_by_hand():
    out = relation_change(torch.tensor([2.0, 1.0, 0.0]), torch.tensor([3.0, 1.0, 0.0]), eps=0.0 + 1e-12)
    torch.testing.assert_close(out, torch.tensor([0.2, 0.0, 0.0]))


def _sym(values01, values02, values12):
    m = torch.zeros(3, 3)
    m[0, 1] = m[1, 0] = values01
    m[0, 2] = m[2, 0] = values02
    m[1, 2] = m[2, 1] = values12
    return m


def test_tem_loss_by_hand():
    # student (k -> k+): 01 1->1, 02 2->2, 12 1->3 ; teacher: 01 1->3, 02 2->2, 12 1->1
    # Delta: student (0, 0, 0.5), teacher (0.5, 0, 0) -> D = (0.5, 0, 0.5)
    student = torch.stack([_sym(1, 2, 1), _sym(1, 2, 3)]).unsqueeze(0)  # (1, 2, 3, 3)
    teacher = torch.stack([_sym(1, 2, 1), _sym(3, 2, 1)]).unsqueeze(0)
    token_w = torch.tensor([[[1.0, 1.0, 1.0], [4.0, 1.0, 1.0]]])  # pair weights k+: 01 2, 02 2, 12 1
    valid = pair_valid_mask(torch.ones(1, 2, 3, dtype=torch.bool))
    loss = tem_loss(student, teacher, pair_weights(token_w), valid, eps=1e-12)
    w01, w02, w12 = math.sqrt(2.0), math.sqrt(2.0), 1.0
    expected = (w01 * 0.5 + w02 * 0.0 + w12 * 0.5) / (w01 + w02 + w12)
    torch.testing.assert_close(loss, torch.tensor(expected))


def test_tem_loss_ignores_pairs_invalid_in_either_keyframe():
    student = torch.stack([_sym(1, 2, 1), _sym(1, 2, 3)]).unsqueeze(0)
    teacher = torch.stack([_sym(1, 2, 1), _sym(3, 2, 1)]).unsqueeze(0)
    valid = pair_valid_mask(torch.tensor([[[True, True, True], [True, False, True]]]))  # token 1 gone at k+
    loss = tem_loss(student, teacher, pair_weights(torch.ones(1, 2, 3)), valid, eps=1e-12)
    torch.testing.assert_close(loss, torch.tensor(0.0))  # only pair 02 remains, D = 0


def test_four_d_and_total_combine_with_weights():
    l4 = four_d_loss(torch.tensor(2.0), torch.tensor(3.0), alpha_geo=0.5, alpha_tem=2.0)
    torch.testing.assert_close(l4, torch.tensor(7.0))
    w = LossWeights(video=1.0, action=2.0, four_d=0.1)
    torch.testing.assert_close(total_loss(torch.tensor(1.0), torch.tensor(1.0), l4, w), torch.tensor(3.7))


def test_distillation_uniform_weights_when_eta_is_one_and_mean_one_otherwise():
    torch.manual_seed(0)
    cfg = DistillConfig(align_dim=8, relevance_dim=4)
    args = (torch.randn(2, 3, 5, 6), torch.randn(2, 3, 5, 4), torch.ones(2, 3, 5, dtype=torch.bool),
            torch.randn(2, 3, 5, 7), torch.randn(2, 3, 9))
    uniform = RelationalDistillation(cfg, 6, 7, 9, action_aware=True, eta=1.0)(*args, True, True)
    torch.testing.assert_close(uniform.token_weights, torch.ones(2, 3, 5))
    aware = RelationalDistillation(cfg, 6, 7, 9, action_aware=True, eta=0.2)(*args, True, True)
    torch.testing.assert_close(aware.token_weights.mean(-1), torch.ones(2, 3))
    assert aware.token_weights.std() > 0.01
    assert aware.geo > 0 and aware.tem > 0


def test_distillation_gradients_reach_student_tokens_and_not_detached_inputs():
    torch.manual_seed(0)
    geo = torch.randn(1, 2, 4, 6, requires_grad=True)
    video = torch.randn(1, 2, 4, 7, requires_grad=True)
    module = RelationalDistillation(DistillConfig(align_dim=8, relevance_dim=4), 6, 7, 9, True, 0.5)
    out = module(geo, torch.randn(1, 2, 4, 3), torch.ones(1, 2, 4, dtype=torch.bool), video,
                 torch.randn(1, 2, 9), True, True)
    (out.geo + out.tem).backward()
    assert geo.grad.abs().sum() > 0 and torch.isfinite(geo.grad).all()
    assert video.grad is None  # detach_relevance_inputs=True
    assert module.w_v.weight.grad.abs().sum() > 0


def test_tem_loss_needs_two_keyframes():
    x = torch.zeros(1, 1, 2, 2)
    with pytest.raises(ValueError, match="needs >= 2 keyframes"):
        tem_loss(x, x, x, x.bool())
