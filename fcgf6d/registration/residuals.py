"""Squared rigid-alignment residuals as dot products, so that many poses score many points in one GEMM.

``||R s + t - d||^2 = |t|^2 + (|s|^2 + |d|^2) - 2 t.d + 2 (R^T t).s - 2 <R, d s^T>`` is the dot
product of a 17-vector of the pose, ``hypothesis_coefficients(R, t)``, with a 17-vector of the
correspondence, ``residual_features(s, d)``. The (B, K) squared residuals of B poses over K
correspondences are then ``coeffs (B, 17) @ features (17, K)``, with no (B, K, 3) temporary; and a
weighted sum of the features, ``weights (B, K) @ features.T``, holds every moment a weighted
Kabsch fit needs (``weighted_moments``). Centre the points first: at ~1 m from the camera their
squares would swamp a 4 mm threshold in float32.
"""

from __future__ import annotations

import torch

__all__ = ["hypothesis_coefficients", "residual_features", "weighted_moments"]


def residual_features(src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
    """(17, K) per-correspondence vectors f_k such that ``||R s_k + t - d_k||^2 = c(R, t) . f_k``.

    Rows: 1, |s|^2 + |d|^2, d (3), s (3), d_i s_j (9, row-major). src, dst: (K, 3), mm.
    """
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"src and dst must both be (K, 3), got {tuple(src.shape)} and {tuple(dst.shape)}")
    ones = torch.ones_like(src[:, :1])
    sq = (src * src).sum(1, keepdim=True) + (dst * dst).sum(1, keepdim=True)
    outer = (dst.unsqueeze(2) * src.unsqueeze(1)).reshape(-1, 9)  # row-major d_i s_j
    return torch.cat([ones, sq, dst, src, outer], dim=1).t().contiguous()


def hypothesis_coefficients(rot: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    """(B, 17) vectors c(R, t) matching ``residual_features``. rot: (B, 3, 3); trans: (B, 3)."""
    t_sq = (trans * trans).sum(1, keepdim=True)
    rt_t = (rot.transpose(1, 2) @ trans.unsqueeze(-1)).squeeze(-1)
    return torch.cat([t_sq, torch.ones_like(t_sq), -2.0 * trans, 2.0 * rt_t, -2.0 * rot.reshape(-1, 9)], dim=1)


def weighted_moments(weights: torch.Tensor, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weighted sums for B Kabsch fits in one product: (sum w, sum w s, sum w d, sum w s d^T).

    Args:
        weights: (B, K) non-negative weights (e.g. 0/1 inlier masks).
        features: (17, K) ``residual_features`` of the correspondences.

    Returns:
        (B,), (B, 3), (B, 3), (B, 3, 3) with ``[b, i, j] = sum_k w_bk s_ki d_kj``.
    """
    sums = weights @ features.t()  # (B, 17)
    d_s = sums[:, 8:17].view(-1, 3, 3)  # [b, i, j] = sum w d_i s_j
    return sums[:, 0], sums[:, 5:8], sums[:, 2:5], d_s.transpose(1, 2)
