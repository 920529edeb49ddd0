"""Action-aware temporal geometric distillation and the total objective (paper eq. student ... total).

For each selected keyframe k in K, with N tokens on the shared patch grid:

    Z^k = P_align(g_pk)                                   student geometry (4D expert, final layer)
    R_4d^k(i,j) = ||Z_i^k - Z_j^k||,  R_T^k(i,j) = ||G_T,i^k - G_T,j^k||        relation matrices
    R_hat = R / mean_{valid (i,j), i != j} R                                    normalised over valid entries
    s_i^k = cos(W_v v_i^k, W_a a_bar_k) / tau,  r^k = softmax_i(s^k)            action relevance
    w_i^k = N ((1 - eta) r_i^k + eta / N),  w_ij^k = sqrt(w_i^k w_j^k)           token / pair weights
    L_geo = sum w_ij^k |R_hat_4d - R_hat_T| / sum w_ij^k
    Delta(R_k, R_k+) = (R_k+ - R_k) / (|R_k+| + |R_k| + eps)
    w_ij^{k,k+} = sqrt(w_ij^k w_ij^{k+}),  D_ij = |Delta(R_hat_4d^k, R_hat_4d^k+) - Delta(R_hat_T^k, R_hat_T^k+)|
    L_tem = sum w_ij^{k,k+} D_ij / sum w_ij^{k,k+}          over consecutive selected pairs (k, k+)
    L_4d = alpha_geo L_geo + alpha_tem L_tem;   L_total = l_v L_video + l_a L_action + l_4d L_4d

Sums run over the batch too (one ratio per batch) and over valid pairs only: i != j and both tokens valid in the
teacher (and, for L_tem, in both keyframes).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from meco_policy.errors import ShapeError, expect_shape
from meco_policy.model.configuration_meco import DistillConfig, LossWeights


# ---------------------------------------------------------------------------------------------- relations
def relation_matrix(features: torch.Tensor) -> torch.Tensor:
    """Pairwise L2 distances R(i, j) = ||x_i - x_j||.

    Args:
        features: (..., N, D).

    Returns:
        (..., N, N), exactly zero on the diagonal; gradients stay finite (the diagonal gets none).
    """
    sq_norm = (features * features).sum(-1)  # (..., N)
    d2 = sq_norm.unsqueeze(-1) + sq_norm.unsqueeze(-2) - 2.0 * features @ features.transpose(-1, -2)
    n = features.shape[-2]
    eye = torch.eye(n, dtype=torch.bool, device=features.device)
    d2 = d2.masked_fill(eye, 0.0).clamp_min(1e-12)
    return torch.sqrt(d2).masked_fill(eye, 0.0)


def pair_valid_mask(valid: torch.Tensor) -> torch.Tensor:
    """Valid relation entries: both tokens valid and i != j.

    Args:
        valid: (..., N) bool token validity.

    Returns:
        (..., N, N) bool.
    """
    n = valid.shape[-1]
    off_diagonal = ~torch.eye(n, dtype=torch.bool, device=valid.device)
    return valid.unsqueeze(-1) & valid.unsqueeze(-2) & off_diagonal


def normalize_relations(relations: torch.Tensor, pair_valid: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Divide each relation matrix by the mean of its valid entries; invalid entries become 0.

    Args:
        relations: (..., N, N) relation matrices.
        pair_valid: (..., N, N) bool valid entries.
        eps: Added to the mean to avoid division by zero.

    Returns:
        (..., N, N) normalised relations R_hat (mean 1 over valid entries).
    """
    weight = pair_valid.to(relations.dtype)
    count = weight.sum((-1, -2), keepdim=True).clamp_min(1.0)
    mean = (relations * weight).sum((-1, -2), keepdim=True) / count
    return relations * weight / (mean + eps)


# ------------------------------------------------------------------------------------------------ weights
def token_relevance(video_proj: torch.Tensor, action_proj: torch.Tensor, tau: float) -> torch.Tensor:
    """r_i = softmax_i( cos(W_v v_i, W_a a_bar) / tau ).

    Args:
        video_proj: (..., N, d) projected video tokens W_v v_i.
        action_proj: (..., d) projected pooled action W_a a_bar of the same segment.
        tau: Temperature (> 0).

    Returns:
        (..., N) relevance, summing to 1 over tokens.
    """
    cosine = F.cosine_similarity(video_proj, action_proj.unsqueeze(-2), dim=-1, eps=1e-8)  # (..., N)
    return torch.softmax(cosine / tau, dim=-1)


def action_aware_weights(relevance: torch.Tensor, eta: float) -> torch.Tensor:
    """w_i = N ((1 - eta) r_i + eta / N): mean 1 over tokens, uniform (all ones) when eta = 1.

    Args:
        relevance: (..., N) softmax relevance.
        eta: Uniform-prior weight in [0, 1].

    Returns:
        (..., N) token weights.
    """
    n = relevance.shape[-1]
    return n * ((1.0 - eta) * relevance + eta / n)


def pair_weights(token_weights: torch.Tensor) -> torch.Tensor:
    """w_ij = sqrt(w_i w_j): (..., N) -> (..., N, N)."""
    return torch.sqrt(token_weights.unsqueeze(-1) * token_weights.unsqueeze(-2))


# ------------------------------------------------------------------------------------------------- losses
def _weighted_mean(values: torch.Tensor, weights: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    w = weights * valid.to(weights.dtype)
    return (w * values).sum() / w.sum().clamp_min(1e-12)


def geo_loss(student: torch.Tensor, teacher: torch.Tensor, weights: torch.Tensor, pair_valid: torch.Tensor) -> torch.Tensor:
    """L_geo^act: weighted mean |R_hat_4d - R_hat_T| over keyframes and valid pairs.

    Args:
        student: (B, K, N, N) normalised student relations.
        teacher: (B, K, N, N) normalised teacher relations.
        weights: (B, K, N, N) pair weights w_ij^k.
        pair_valid: (B, K, N, N) bool.

    Returns:
        Scalar loss (0 when no pair is valid).
    """
    return _weighted_mean((student - teacher).abs(), weights, pair_valid)


def relation_change(relations: torch.Tensor, relations_next: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Delta(R_k, R_k+) = (R_k+ - R_k) / (|R_k+| + |R_k| + eps), elementwise; values in (-1, 1)."""
    return (relations_next - relations) / (relations_next.abs() + relations.abs() + eps)


def tem_loss(
    student: torch.Tensor, teacher: torch.Tensor, weights: torch.Tensor, pair_valid: torch.Tensor, eps: float = 1e-6
) -> torch.Tensor:
    """L_tem^act over consecutive selected keyframes (k, k+) along axis 1.

    Args:
        student, teacher: (B, K, N, N) normalised relations, K >= 2.
        weights: (B, K, N, N) pair weights w_ij^k; the pair-of-frames weight is sqrt(w_ij^k w_ij^k+).
        pair_valid: (B, K, N, N) bool; an entry counts when valid in both keyframes.
        eps: Epsilon of Delta.

    Returns:
        Scalar loss.
    """
    if student.shape[1] < 2:
        raise ShapeError(f"student: L_tem needs >= 2 keyframes on axis 1, got shape {tuple(student.shape)}")
    d_student = relation_change(student[:, :-1], student[:, 1:], eps)  # (B, K-1, N, N)
    d_teacher = relation_change(teacher[:, :-1], teacher[:, 1:], eps)
    w = torch.sqrt(weights[:, :-1] * weights[:, 1:])
    valid = pair_valid[:, :-1] & pair_valid[:, 1:]
    return _weighted_mean((d_student - d_teacher).abs(), w, valid)


def four_d_loss(l_geo: torch.Tensor, l_tem: torch.Tensor, alpha_geo: float, alpha_tem: float) -> torch.Tensor:
    """L_4d = alpha_geo L_geo + alpha_tem L_tem."""
    return alpha_geo * l_geo + alpha_tem * l_tem


def total_loss(l_video: torch.Tensor, l_action: torch.Tensor, l_4d: torch.Tensor, weights: LossWeights) -> torch.Tensor:
    """L_total = lambda_video L_video + lambda_action L_action + lambda_4d L_4d."""
    return weights.video * l_video + weights.action * l_action + weights.four_d * l_4d


# ------------------------------------------------------------------------------------------ the module
class DistillOutput(NamedTuple):
    """Relational distillation terms.

    Attributes:
        geo: L_geo^act (scalar; zero tensor when disabled).
        tem: L_tem^act (scalar; zero tensor when disabled).
        token_weights: (B, K, N) weights w_i^k used (detached), for logging/inspection.
    """

    geo: torch.Tensor
    tem: torch.Tensor
    token_weights: torch.Tensor


class RelationalDistillation(nn.Module):
    """Training-only alignment modules: P_align and the action-relevance projections W_v, W_a.

    Args:
        config: Distillation settings.
        geo_width: Width of the 4D expert tokens g_pk.
        video_width: Width of the video tokens v_i^k.
        action_width: Width of the pooled action tokens a_bar_k.
        action_aware: Build W_v, W_a; otherwise weights are uniform.
        eta: Uniform-prior weight actually used (1 when not action-aware).
    """

    def __init__(self, config: DistillConfig, geo_width: int, video_width: int, action_width: int,
                 action_aware: bool, eta: float) -> None:
        super().__init__()
        self.config, self.eta, self.action_aware = config, eta, action_aware
        self.p_align = nn.Sequential(nn.Linear(geo_width, config.align_dim), nn.GELU(),
                                     nn.Linear(config.align_dim, config.align_dim))
        if action_aware:
            self.w_v = nn.Linear(video_width, config.relevance_dim, bias=False)
            self.w_a = nn.Linear(action_width, config.relevance_dim, bias=False)

    def token_weights(self, video_tokens: torch.Tensor, action_pooled: torch.Tensor) -> torch.Tensor:
        """w_i^k from video tokens (B, K, N, d_v) and pooled actions (B, K, d_a) -> (B, K, N)."""
        batch, k, n, _ = video_tokens.shape
        if not self.action_aware:
            return torch.ones(batch, k, n, device=video_tokens.device, dtype=video_tokens.dtype)
        if self.config.detach_relevance_inputs:
            video_tokens, action_pooled = video_tokens.detach(), action_pooled.detach()
        relevance = token_relevance(self.w_v(video_tokens), self.w_a(action_pooled), self.config.tau)
        return action_aware_weights(relevance, self.eta)

    def forward(self, geo_tokens: torch.Tensor, teacher_tokens: torch.Tensor, valid: torch.Tensor,
                video_tokens: torch.Tensor, action_pooled: torch.Tensor, use_geo: bool, use_tem: bool) -> DistillOutput:
        """Relational losses on the selected keyframes.

        Args:
            geo_tokens: (B, K, N, d_4d) 4D expert final-layer tokens g_pk.
            teacher_tokens: (B, K, N, D_geo) clean teacher tokens g_bar_k.
            valid: (B, K, N) bool teacher validity.
            video_tokens: (B, K, N, d_v) video expert final-layer tokens of the same keyframes.
            action_pooled: (B, K, d_a) action expert final-layer tokens mean-pooled over each segment.
            use_geo, use_tem: Which terms to compute.

        Returns:
            :class:`DistillOutput`.
        """
        b, k, n, _ = geo_tokens.shape
        expect_shape("teacher_tokens", tuple(teacher_tokens.shape), (b, k, n, None))
        expect_shape("valid", tuple(valid.shape), (b, k, n))
        eps = self.config.relation_eps
        pair_valid = pair_valid_mask(valid)  # (B, K, N, N)
        student = normalize_relations(relation_matrix(self.p_align(geo_tokens)), pair_valid, eps)
        with torch.no_grad():
            target = normalize_relations(relation_matrix(teacher_tokens.to(student.dtype)), pair_valid, eps)
        weights = self.token_weights(video_tokens, action_pooled)  # (B, K, N)
        w_pair = pair_weights(weights)
        zero = student.new_zeros(())
        l_geo = geo_loss(student, target, w_pair, pair_valid) if use_geo else zero
        l_tem = tem_loss(student, target, w_pair, pair_valid, self.config.delta_eps) if use_tem else zero
        return DistillOutput(geo=l_geo, tem=l_tem, token_weights=weights.detach())
