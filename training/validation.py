"""Held-out scoring during training: the correct-match share (FMR's inlier ratio).

For one pair: mutual nearest neighbours of object vs scene features; the share of them whose
object point, moved by the ground-truth pose, lies within tau1 (2 voxels) of its scene point.
The chance level of a pair is the share random matching would reach: for each object point,
the fraction of scene voxels within tau1 of its true location.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from fcgf6d.features import make_sparse_batch
from fcgf6d.geometry import transform_points
from fcgf6d.matching import mutual_nearest
from fcgf6d.nets import FeaturePair
from training.data import PairSample

__all__ = ["MatchScore", "chance_share", "correct_match_share", "pair_features", "score_pairs"]


@dataclass(frozen=True)
class MatchScore:
    """Mean over pairs of the correct-match share, of its chance level, of the unseen share
    (`correct_match_share`), and matches per pair."""

    share: float
    chance: float
    matches: float
    pairs: int
    unseen: float = 0.0

    def as_dict(self, prefix: str = "val_") -> dict[str, float]:
        return {
            f"{prefix}share": self.share,
            f"{prefix}chance": self.chance,
            f"{prefix}unseen": self.unseen,
            f"{prefix}matches": self.matches,
            f"{prefix}pairs": float(self.pairs),
        }


def correct_match_share(
    obj_feats: torch.Tensor,
    scene_feats: torch.Tensor,
    obj_points_cam: np.ndarray,
    scene_points_mm: np.ndarray,
    tau_mm: float,
    unseen_mm: float | None = None,
) -> tuple[float, int, float]:
    """Share of mutual-NN feature matches within `tau_mm` after the GT transform, and the share
    of wrong ones whose object point is *unseen*: farther than `unseen_mm` (default `tau_mm`)
    from every scene point, on the object's far side or under an occluder, where no scene point
    can be its match. Those are the matches that turn a pose over (the flips of near-symmetric
    objects). The unseen share is at most 1 - the correct share.

    Args:
        obj_feats: (M, F), scene_feats: (N, F) features.
        obj_points_cam: (M, 3) object points moved into the camera frame by the GT pose, mm.
        scene_points_mm: (N, 3) scene points, mm.
    Returns:
        (share, number of mutual matches, unseen share); both shares are 0 with no match.
    """
    pairs = mutual_nearest(obj_feats.float(), scene_feats.float()).cpu().numpy()
    if pairs.shape[0] == 0:
        return 0.0, 0, 0.0
    matched_cam = obj_points_cam[pairs[:, 0]]
    err = np.linalg.norm(matched_cam - scene_points_mm[pairs[:, 1]], axis=1)
    nearest_scene_mm, _ = cKDTree(scene_points_mm).query(matched_cam)
    correct = err < tau_mm
    unseen = ~correct & (nearest_scene_mm > (tau_mm if unseen_mm is None else unseen_mm))
    return float(correct.mean()), int(pairs.shape[0]), float(unseen.mean())


def chance_share(obj_points_cam: np.ndarray, scene_points_mm: np.ndarray, tau_mm: float) -> float:
    """Expected correct-match share of random matches: mean over object points of the fraction
    of scene points within `tau_mm` of it."""
    if scene_points_mm.shape[0] == 0:
        return 0.0
    counts = cKDTree(scene_points_mm).query_ball_point(obj_points_cam, r=tau_mm, return_length=True)
    return float(np.mean(counts) / scene_points_mm.shape[0])


@torch.no_grad()
def pair_features(
    model: FeaturePair,
    pairs: Sequence[PairSample],
    device: torch.device,
    normalize: bool,
    autocast: bool = False,
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(object features, scene features) of each pair, float32, from one network pass."""
    obj = make_sparse_batch([p.obj_coords for p in pairs], [p.obj_feats for p in pairs], device)
    scene = make_sparse_batch([p.scene_coords for p in pairs], [p.scene_feats for p in pairs], device)
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast and device.type == "cuda"):
        fo, fs = model(obj, scene)
    fo, fs = fo.feats.float(), fs.feats.float()
    if normalize:
        fo, fs = torch.nn.functional.normalize(fo, dim=1), torch.nn.functional.normalize(fs, dim=1)
    fo_list = torch.split(fo, [p.obj_coords.shape[0] for p in pairs])
    fs_list = torch.split(fs, [p.scene_coords.shape[0] for p in pairs])
    return list(zip(fo_list, fs_list, strict=True))


@torch.no_grad()
def score_pairs(
    model: FeaturePair,
    pairs: Sequence[PairSample],
    device: torch.device,
    voxel_mm: float,
    normalize: bool,
    tau1_voxels: float = 2.0,
    batch_size: int = 8,
    autocast: bool = False,
) -> MatchScore:
    """Correct-match share of `model` (in eval mode for the call) on fixed held-out pairs."""
    was_training = model.training
    model.eval()
    tau = tau1_voxels * voxel_mm
    shares, chances, matches, unseen = [], [], [], []
    try:
        for start in range(0, len(pairs), batch_size):
            chunk = pairs[start : start + batch_size]
            for pair, (fo, fs) in zip(chunk, pair_features(model, chunk, device, normalize, autocast), strict=True):
                obj_cam = transform_points(pair.obj_points_mm.astype(np.float64), pair.R, pair.t)
                share, n, unseen_share = correct_match_share(fo, fs, obj_cam, pair.scene_points_mm, tau)
                shares.append(share)
                unseen.append(unseen_share)
                matches.append(n)
                chances.append(chance_share(obj_cam, pair.scene_points_mm, tau))
    finally:
        model.train(was_training)
    return MatchScore(float(np.mean(shares)), float(np.mean(chances)), float(np.mean(matches)), len(pairs), float(np.mean(unseen)))
