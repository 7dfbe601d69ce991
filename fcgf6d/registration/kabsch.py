"""Least-squares rigid alignment (Kabsch / Umeyama without scale), batched, in torch."""

from __future__ import annotations

import torch

__all__ = ["kabsch", "det3", "rotation_from_covariance"]


def det3(m: torch.Tensor) -> torch.Tensor:
    """Determinants (...,) of (..., 3, 3) matrices by the triple product.

    Written out because ``torch.linalg.det`` on many 3 x 3 matrices costs more on the CPU than
    the SVD it accompanies.
    """
    a, b, c = m[..., 0, :], m[..., 1, :], m[..., 2, :]
    return (a * torch.linalg.cross(b, c, dim=-1)).sum(-1)


def kabsch(src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotations and translations minimising ``sum_i w_i ||R src_i + t - dst_i||^2``, per batch.

    Args:
        src: (B, n, 3) source points (n >= 3 for a unique answer).
        dst: (B, n, 3) destination points, same dtype and device.
        weights: (B, n) non-negative weights, or None for uniform.

    Returns:
        R: (B, 3, 3) proper rotations (det +1: reflections are fixed by flipping the axis of the
        smallest singular value).
        t: (B, 3) translations.
    """
    if src.ndim != 3 or src.shape[-1] != 3 or src.shape != dst.shape:
        raise ValueError(f"src and dst must both be (B, n, 3), got {tuple(src.shape)} and {tuple(dst.shape)}")
    if weights is None:
        mu_src, mu_dst = src.mean(1), dst.mean(1)
        w = None
    else:
        if weights.shape != src.shape[:2]:
            raise ValueError(f"weights must be (B, n) = {tuple(src.shape[:2])}, got {tuple(weights.shape)}")
        w = weights / weights.sum(1, keepdim=True).clamp_min(torch.finfo(weights.dtype).tiny)
        mu_src = (w.unsqueeze(-1) * src).sum(1)
        mu_dst = (w.unsqueeze(-1) * dst).sum(1)
    src_c = src - mu_src.unsqueeze(1)
    dst_c = dst - mu_dst.unsqueeze(1)
    if w is not None:
        src_c = src_c * w.unsqueeze(-1)
    rot = rotation_from_covariance(src_c.transpose(1, 2) @ dst_c)
    trans = mu_dst - (rot @ mu_src.unsqueeze(-1)).squeeze(-1)
    return rot, trans


def rotation_from_covariance(cov: torch.Tensor) -> torch.Tensor:
    """Kabsch's rotation (B, 3, 3) from the cross-covariances ``cov = sum_i w_i src_i dst_i^T``
    (B, 3, 3) of centred points: proper (det +1; a reflection is fixed by flipping the axis of
    the smallest singular value)."""
    if cov.ndim != 3 or cov.shape[1:] != (3, 3):
        raise ValueError(f"cov must be (B, 3, 3), got {tuple(cov.shape)}")
    u, _, vh = torch.linalg.svd(cov)
    v = vh.transpose(1, 2)
    sign = torch.where(det3(v @ u.transpose(1, 2)) < 0, -1.0, 1.0).to(cov.dtype)
    v = torch.cat([v[..., :2], v[..., 2:] * sign.view(-1, 1, 1)], dim=-1)
    return v @ u.transpose(1, 2)
