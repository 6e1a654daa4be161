"""Loss terms: L = L_dyn + λ_cls·L_cls + λ_pair·L_pair (+ λ_cons·L_cons, the planner-conservative term)."""

from __future__ import annotations

import torch
from torch.distributions import Normal, kl_divergence
from torch.nn import functional as F


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the real (unpadded) observation entries; mask broadcasts over time."""
    mask = mask[:, None, :].expand_as(pred)
    return ((pred - target) ** 2 * mask).sum() / mask.sum().clamp(min=1.0)


def masked_bce(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Binary cross-entropy over the predicates each task has; mask [B, P] broadcasts over time."""
    mask = mask[:, None, :].expand_as(logits)
    loss = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    return (loss * mask).sum() / mask.sum().clamp(min=1.0)


def balanced_kl(post: Normal, prior: Normal, alpha: float = 0.8, free_nats: float = 1.0) -> torch.Tensor:
    """KL balancing (DreamerV2): α·KL(sg(q)‖p) + (1−α)·KL(q‖sg(p)) over [B, H, latent] Gaussians, each term
    summed over the latent, averaged over the batch and clipped below at `free_nats` per step."""
    def per_step(q: Normal, p: Normal) -> torch.Tensor:
        return kl_divergence(q, p).sum(-1).mean(0).clamp(min=free_nats).mean()

    q_sg, p_sg = Normal(post.mean.detach(), post.stddev.detach()), Normal(prior.mean.detach(), prior.stddev.detach())
    return alpha * per_step(q_sg, prior) + (1 - alpha) * per_step(post, p_sg)


def success_bce(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """L_cls: success classification on the final step."""
    return F.binary_cross_entropy_with_logits(logits, labels)


def pair_margin(z_pos: torch.Tensor, z_neg: torch.Tensor, margin: float = 1.0) -> torch.Tensor:
    """L_pair = mean [m − z(x⁺) + z(x⁻)]₊ over verified (positive, paired negative) pairs."""
    return F.relu(margin - z_pos + z_neg).mean()


def conservative_margin(logit_pos: torch.Tensor, logit_picks: torch.Tensor, margin: float = 1.0) -> torch.Tensor:
    """Mean softplus(z(pick) − z(a⁺) + m) over each start's planner picks ([B] and [B, K] logits): it penalises a
    pick scored above a⁺ or within the margin below it, and tends to 0 as a⁺ leads every pick by more than m."""
    return F.softplus(logit_picks - logit_pos[..., None] + margin).mean()


def calibrated_success(logit_pos: torch.Tensor, logit_fail: torch.Tensor | None = None,
                       logit_success: torch.Tensor | None = None) -> torch.Tensor:
    """BCE of a calibrated success predictor: a⁺ → 1, verified failures → 0, picks the simulator (or the data
    engine) verified as successes → 1; the mean over every logit given."""
    parts = [(logit_pos, 1.0), (logit_fail, 0.0), (logit_success, 1.0)]
    logits = torch.cat([z.reshape(-1) for z, _ in parts if z is not None])
    labels = torch.cat([torch.full((z.numel(),), y) for z, y in parts if z is not None])
    return F.binary_cross_entropy_with_logits(logits, labels)


def conservative_loss(logit_pos: torch.Tensor, logit_picks: torch.Tensor, margin: float = 1.0,
                      logit_fail: torch.Tensor | None = None,
                      logit_success: torch.Tensor | None = None) -> torch.Tensor:
    """The conservative objective for any differentiable scorer: `conservative_margin` over the picks not verified
    as successes plus `calibrated_success` (add it to the model's own dynamics and paired-ranking terms)."""
    return (conservative_margin(logit_pos, logit_picks, margin)
            + calibrated_success(logit_pos, logit_fail, logit_success))
