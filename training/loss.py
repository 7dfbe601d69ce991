"""FCGF6D training losses on (object, scene) feature pairs.

`hardest_contrastive_loss` is the paper's loss: l_pos = mean(relu(d_pos - m_pos)^2) over the
positives, hardest negatives mined for every positive with safety radii (object anchors among the
object's voxels, scene anchors among a random subset of scene voxels; optionally also across
clouds), l_neg = mean(relu(m_neg - d_neg)^2), total w_pos l_pos + w_obj l_neg_obj + w_scene
l_neg_scene. `infonce_loss` is a two-way cross-cloud InfoNCE over the matched features (the
feasibility study found it learns several times faster on a CPU budget).

Distances are L2 in feature space; all loss arithmetic runs in float32 whatever the autocast dtype.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from training.config import LossConfig
from training.mining import hardest_negatives, squared_distances

__all__ = ["LossPair", "LossTerms", "compute_loss", "hardest_contrastive_loss", "infonce_loss"]

_EPS = 1e-12


@dataclass
class LossPair:
    """One (object, scene instance) training pair, on one device.

    obj_feats: (M, F) object voxel features; scene_feats: (N, F) scene voxel features.
    obj_points_mm: (M, 3) object voxel points, model frame.
    scene_points_mm: (N, 3) scene voxel points, camera frame.
    positives: (P, 2) int64 [object index, scene index].
    radius_obj_mm / radius_scene_mm: safety radii tau_N for each side.
    """

    obj_feats: torch.Tensor
    scene_feats: torch.Tensor
    obj_points_mm: torch.Tensor
    scene_points_mm: torch.Tensor
    positives: torch.Tensor
    radius_obj_mm: float
    radius_scene_mm: float

    def __post_init__(self) -> None:
        m, n = self.obj_feats.shape[0], self.scene_feats.shape[0]
        if self.obj_points_mm.shape != (m, 3) or self.scene_points_mm.shape != (n, 3):
            raise ValueError(
                f"points must be ({m}, 3) and ({n}, 3), got {tuple(self.obj_points_mm.shape)} and {tuple(self.scene_points_mm.shape)}"
            )
        if self.positives.ndim != 2 or self.positives.shape[1] != 2:
            raise ValueError(f"positives must have shape (P, 2), got {tuple(self.positives.shape)}")


@dataclass
class LossTerms:
    """The total loss (scalar tensor with grad) and its parts as floats for logging."""

    total: torch.Tensor
    parts: dict[str, float]


def _distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise L2 distance with a gradient that stays finite at zero. a, b: (K, F) -> (K,)."""
    return ((a - b) ** 2).sum(1).clamp_min(_EPS).sqrt()


def _scene_candidates(n: int, k: int, generator: torch.Generator, device: torch.device) -> torch.Tensor:
    """(min(n, k),) int64 random voxel indices out of n (the paper's 10,000 scene negative
    candidates; also the InfoNCE extra negatives on either side)."""
    if k >= n:
        return torch.arange(n, device=device)
    return torch.randperm(n, generator=generator)[:k].to(device)


def _mean_or_zero(values: list[torch.Tensor], like: torch.Tensor) -> torch.Tensor:
    cat = torch.cat(values) if values else like.new_zeros(0)
    return cat.mean() if cat.numel() else like.sum() * 0.0  # keeps the graph for DDP


def hardest_contrastive_loss(pairs: Sequence[LossPair], cfg: LossConfig, generator: torch.Generator) -> LossTerms:
    """The paper's hardest-contrastive loss with safety radii, over a batch of pairs.

    Means run over all positives (and all anchors with a valid negative) of the batch.
    `generator` (CPU) draws the scene negative candidates.
    """
    if not pairs:
        raise ValueError("need at least one pair")
    d_pos, d_neg_obj, d_neg_scene = [], [], []
    for pair in pairs:
        if pair.positives.shape[0] == 0:
            continue
        fo, fs = pair.obj_feats.float(), pair.scene_feats.float()
        i, j = pair.positives[:, 0], pair.positives[:, 1]
        anchor_o, anchor_s = fo[i], fs[j]
        d_pos.append(_distance(anchor_o, anchor_s))
        cand = _scene_candidates(fs.shape[0], cfg.scene_candidates, generator, fs.device)
        pts_o, pts_s = pair.obj_points_mm, pair.scene_points_mm
        # Object anchors: candidates on the object (within) and/or in the scene (cross).
        sides = []
        if cfg.negatives in ("within", "both"):
            sides.append((fo, pts_o[i], pts_o, pair.radius_obj_mm))
        if cfg.negatives in ("cross", "both"):
            sides.append((fs[cand], pts_s[j], pts_s[cand], pair.radius_scene_mm))
        d_neg_obj.append(_hardest_distance(anchor_o, sides, cfg.chunk_elements))
        sides = []
        if cfg.negatives in ("within", "both"):
            sides.append((fs[cand], pts_s[j], pts_s[cand], pair.radius_scene_mm))
        if cfg.negatives in ("cross", "both"):
            sides.append((fo, pts_o[i], pts_o, pair.radius_obj_mm))
        d_neg_scene.append(_hardest_distance(anchor_s, sides, cfg.chunk_elements))
    like = pairs[0].obj_feats
    pos = _mean_or_zero([F.relu(d - cfg.pos_margin) ** 2 for d in d_pos], like)
    neg_obj = _mean_or_zero([F.relu(cfg.neg_margin - d) ** 2 for d in d_neg_obj], like)
    neg_scene = _mean_or_zero([F.relu(cfg.neg_margin - d) ** 2 for d in d_neg_scene], like)
    total = cfg.pos_weight * pos + cfg.neg_obj_weight * neg_obj + cfg.neg_scene_weight * neg_scene
    if not d_pos:  # no positives anywhere: a zero loss that still touches every feature
        total = total + sum(p.obj_feats.sum() * 0.0 + p.scene_feats.sum() * 0.0 for p in pairs)
    all_pos = torch.cat(d_pos).detach() if d_pos else like.new_zeros(0)
    all_neg = torch.cat(d_neg_obj + d_neg_scene).detach() if d_pos else like.new_zeros(0)
    parts = {
        "loss": float(total.detach()),
        "pos": float(pos.detach()),
        "neg_obj": float(neg_obj.detach()),
        "neg_scene": float(neg_scene.detach()),
        "d_pos": float(all_pos.mean()) if all_pos.numel() else 0.0,
        "d_neg": float(all_neg.mean()) if all_neg.numel() else 0.0,
        "positives": float(all_pos.numel()),
    }
    return LossTerms(total=total, parts=parts)


def _hardest_distance(
    anchors: torch.Tensor,
    sides: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]],
    chunk_elements: int,
) -> torch.Tensor:
    """Feature distance (with grad) from each anchor to its hardest valid negative over one or
    two candidate sets (feats, anchor points, candidate points, radius); anchors with no valid
    candidate are dropped. anchors: (A, F) -> (A',)."""
    best_d = None
    for feats, a_pts, c_pts, radius in sides:
        idx, valid = hardest_negatives(anchors.detach(), feats.detach(), a_pts, c_pts, radius, chunk_elements)
        d = _distance(anchors, feats[idx])
        d = torch.where(valid, d, torch.full_like(d, float("inf")))
        best_d = d if best_d is None else torch.minimum(best_d, d)
    assert best_d is not None
    return best_d[torch.isfinite(best_d)]


def infonce_loss(pairs: Sequence[LossPair], cfg: LossConfig, generator: torch.Generator) -> LossTerms:
    """Two-way cross-cloud InfoNCE over the positives of each pair.

    Logits are -||f_o - f_s||^2 / (2 T): for unit features this is cos / T up to a constant, so
    training and the service's L2 nearest-neighbour matching agree. Object -> scene rows compete
    against the other matched scene voxels plus `cfg.infonce_scene_negatives` random scene voxels;
    scene -> object rows against the other matched object voxels plus
    `cfg.infonce_object_negatives` random object voxels. Candidates inside the safety
    radius of the anchor's true match (near-positives) are masked out.
    """
    if not pairs:
        raise ValueError("need at least one pair")
    losses_o2s, losses_s2o, d_pos = [], [], []
    accuracy = []
    for pair in pairs:
        n_pos = pair.positives.shape[0]
        if n_pos == 0:
            continue
        fo, fs = pair.obj_feats.float(), pair.scene_feats.float()
        i, j = pair.positives[:, 0], pair.positives[:, 1]
        a, b = fo[i], fs[j]
        d_pos.append(_distance(a, b).detach())
        # Object -> scene: matched scene voxels, then extra random scene voxels.
        loss, correct = _infonce_rows(
            a, fs, j, cfg.infonce_scene_negatives, pair.scene_points_mm, pair.radius_scene_mm, cfg.temperature, generator
        )
        losses_o2s.append(loss)
        accuracy.append(correct.float())
        # Scene -> object: matched object voxels, then extra random object voxels. Only the extra
        # ones reach the side the camera does not see: without them nothing keeps a scene voxel
        # away from the hidden side's features, and mutual matching over the whole object model
        # then pairs it with a point there (the flipped poses of near-symmetric objects).
        loss, _ = _infonce_rows(b, fo, i, cfg.infonce_object_negatives, pair.obj_points_mm, pair.radius_obj_mm, cfg.temperature, generator)
        losses_s2o.append(loss)
    like = pairs[0].obj_feats
    o2s = _mean_or_zero(losses_o2s, like)
    s2o = _mean_or_zero(losses_s2o, like)
    total = 0.5 * (o2s + s2o)
    if not d_pos:
        total = total + sum(p.obj_feats.sum() * 0.0 + p.scene_feats.sum() * 0.0 for p in pairs)
    all_pos = torch.cat(d_pos) if d_pos else like.new_zeros(0)
    acc = torch.cat(accuracy) if accuracy else like.new_zeros(0)
    parts = {
        "loss": float(total.detach()),
        "nce_o2s": float(o2s.detach()),
        "nce_s2o": float(s2o.detach()),
        "nce_acc": float(acc.mean()) if acc.numel() else 0.0,
        "d_pos": float(all_pos.mean()) if all_pos.numel() else 0.0,
        "positives": float(all_pos.numel()),
    }
    return LossTerms(total=total, parts=parts)


def _infonce_rows(
    anchors: torch.Tensor,
    feats: torch.Tensor,
    matched: torch.Tensor,
    extra: int,
    points_mm: torch.Tensor,
    radius_mm: float,
    temperature: float,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One InfoNCE direction. Anchor k (anchors: (P, F)) competes for its positive feats[matched[k]]
    against the other matched rows of `feats` (N, F) plus `extra` random ones; candidates within
    `radius_mm` of the true match (points_mm: (N, 3)) are masked. Returns the (P,) cross-entropy
    and whether each anchor's best candidate is its positive."""
    n_pos = matched.shape[0]
    cols = matched
    if extra > 0:
        cols = torch.cat([matched, _scene_candidates(feats.shape[0], extra, generator, feats.device)])
    logits = -squared_distances(anchors, feats[cols]) / (2.0 * temperature)
    near = squared_distances(points_mm[matched].double(), points_mm[cols].double())
    near = (near <= radius_mm**2 + 1e-6) | (matched[:, None] == cols[None, :])
    near[:, :n_pos] &= ~torch.eye(n_pos, dtype=torch.bool, device=anchors.device)
    logits = logits.masked_fill(near, float("-inf"))
    target = torch.arange(n_pos, device=anchors.device)
    return F.cross_entropy(logits, target, reduction="none"), logits.argmax(1) == target


def compute_loss(pairs: Sequence[LossPair], cfg: LossConfig, generator: torch.Generator) -> LossTerms:
    """Dispatch on `cfg.kind` ("hardest_contrastive" or "infonce")."""
    if cfg.kind == "hardest_contrastive":
        return hardest_contrastive_loss(pairs, cfg, generator)
    if cfg.kind == "infonce":
        return infonce_loss(pairs, cfg, generator)
    raise ValueError(f"unknown loss kind {cfg.kind!r}")
