"""The three DC2-Net losses (paper eqs. 2-6). Shapes: B segments, 6 DOF, F feature channels.

- :func:`mse_loss` (eq. 2): ``mean_{b,d} (theta_bd - pred_bd)^2``.
- :func:`casewise_correlation_loss` (eq. 3): for every case c in the batch with at least
  two segments and every DOF d, the Pearson correlation r_cd between the labels and the
  predictions over the segments of that case; loss ``1 - mean_{c,d} r_cd``. Cases with one
  segment carry no correlation and are left out. Zero variance is guarded:
  ``r = sum(dt dp) / sqrt((sum dt^2 + eps) (sum dp^2 + eps))`` is finite with bounded
  gradient, and a constant prediction gives r = 0.
- :func:`margin_ranking_loss` (eqs. 4-5), over all triplets (a, j, k) of distinct
  segments in the batch, by (B, B, B) tensor operations::

      alpha = sign(|theta_a - theta_j| - |theta_a - theta_k|)
      l_ajk = max(0, alpha * (|f_a - f_k| - |f_a - f_j|) + M)

  Our reading: the paper names j the "near" and k the "far" sample, and alpha fixes the
  order when the sampled pair is the other way round. If j really is nearer in label
  space (alpha = -1), ``l = max(0, |f_a - f_j| - |f_a - f_k| + M)``: the near sample must be
  closer than the far one in feature space by the margin M, the usual triplet ranking.
  The expression is symmetric in (j, k), so every unordered pair is counted twice
  (harmless for a mean). Ties (alpha = 0) are left out. Label distances use the
  normalised labels (so mm and degrees weigh alike); features are the pooled (B, F)
  vectors, unnormalised, as in the paper.
- :class:`DC2Loss`: ``w_mse * L_mse + w_corr * L_corr + w_margin * L_margin`` (eq. 6,
  paper weights 5, 1, 1), returning every term.
"""
from __future__ import annotations

from typing import NamedTuple

import torch

EPS = 1e-3  # added to the per-case sums of squares (normalised units): bounds the gradient at zero variance


def _check(pred, target, name):
    if pred.shape != target.shape or pred.ndim != 2:
        raise ValueError(f"{name}: pred and target must both be (B, D), got {tuple(pred.shape)} and {tuple(target.shape)}")


def mse_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 2: (B, 6) predictions and labels -> scalar mean squared error."""
    _check(pred, target, "mse_loss")
    return ((pred - target) ** 2).mean()


def casewise_correlation_loss(pred: torch.Tensor, target: torch.Tensor, case: torch.Tensor, *,
                              eps: float = EPS) -> torch.Tensor:
    """Eq. 3 per case: (B, 6) pred, (B, 6) target, (B,) integer case ids -> scalar in [0, 2].

    Returns 0 (still attached to the graph) when no case has two segments.
    """
    _check(pred, target, "casewise_correlation_loss")
    if case.ndim != 1 or case.shape[0] != pred.shape[0]:
        raise ValueError(f"case must be (B,) = ({pred.shape[0]},) ids, got {tuple(case.shape)}")
    _, inv = torch.unique(case, return_inverse=True)
    onehot = torch.nn.functional.one_hot(inv).to(pred.dtype).T  # (C, B)
    counts = onehot.sum(1, keepdim=True)  # (C, 1)
    valid = counts[:, 0] >= 2
    if not bool(valid.any()):
        return pred.sum() * 0.0
    dp = pred - (onehot @ pred / counts)[inv]
    dt = target - (onehot @ target / counts)[inv]
    cov = onehot @ (dp * dt)  # (C, 6)
    r = cov / torch.sqrt((onehot @ (dp * dp) + eps) * (onehot @ (dt * dt) + eps))
    return 1.0 - r[valid].mean()


def _pairwise_distance(x: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """(B, D) -> (B, B) Euclidean distances, differentiable at 0 (zero gradient there)."""
    d2 = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    return torch.sqrt(d2 + eps) - eps ** 0.5


def margin_ranking_loss(features: torch.Tensor, target: torch.Tensor, *, margin: float = 0.25) -> torch.Tensor:
    """Eqs. 4-5 over all triplets of the batch: (B, F) features, (B, 6) labels -> scalar.

    Returns 0 (attached) for B < 3 or when every triplet is a tie.
    """
    if features.ndim != 2 or target.ndim != 2 or features.shape[0] != target.shape[0]:
        raise ValueError(f"margin_ranking_loss: features (B, F) and target (B, 6) needed, got "
                         f"{tuple(features.shape)} and {tuple(target.shape)}")
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    b = features.shape[0]
    if b < 3:
        return features.sum() * 0.0
    df = _pairwise_distance(features)  # (B, B)
    with torch.no_grad():
        dt = _pairwise_distance(target.detach())
        alpha = torch.sign(dt[:, :, None] - dt[:, None, :])  # [a, j, k]
        eye = torch.eye(b, dtype=torch.bool, device=features.device)
        distinct = ~(eye[:, :, None] | eye[:, None, :] | eye[None, :, :])
        mask = distinct & (alpha != 0)
    if not bool(mask.any()):
        return features.sum() * 0.0
    term = alpha * (df[:, None, :] - df[:, :, None]) + margin  # alpha * (|f_a - f_k| - |f_a - f_j|) + M
    return torch.relu(term)[mask].mean()


class LossTerms(NamedTuple):
    total: torch.Tensor
    mse: torch.Tensor
    corr: torch.Tensor
    margin: torch.Tensor


class DC2Loss(torch.nn.Module):
    """Eq. 6: ``w_mse * mse + w_corr * corr + w_margin * margin``; a zero weight skips its term."""

    def __init__(self, w_mse: float = 5.0, w_corr: float = 1.0, w_margin: float = 1.0, margin: float = 0.25):
        super().__init__()
        if min(w_mse, w_corr, w_margin, margin) < 0:
            raise ValueError(f"loss weights and margin must be >= 0, got {(w_mse, w_corr, w_margin, margin)}")
        self.w = (float(w_mse), float(w_corr), float(w_margin))
        self.margin = float(margin)

    def forward(self, pred, features, target, case) -> LossTerms:
        zero = pred.sum() * 0.0
        mse = mse_loss(pred, target)
        corr = casewise_correlation_loss(pred, target, case) if self.w[1] > 0 else zero
        marg = margin_ranking_loss(features, target, margin=self.margin) if self.w[2] > 0 else zero
        total = self.w[0] * mse + self.w[1] * corr + self.w[2] * marg
        return LossTerms(total, mse.detach(), corr.detach(), marg.detach())
