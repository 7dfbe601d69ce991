"""The samples format's points sit where the ground-truth poses put the objects.

Training mines positives within tau_P (4-6 mm) of the posed object, so a sample folder whose
points are shifted by the pre-processing teaches wrong correspondences. Folders made before
`measured_depth` let the hole filling move every measured pixel (5-20 mm toward the camera).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from paths import LMO_MODELS
from training.samples import convert_split, load_frame, load_objects, read_meta
from training.tiny import render_tiny_samples

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def kept(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return render_tiny_samples(tmp_path_factory.mktemp("samples"), LMO_MODELS)


def _offsets_mm(samples: Path) -> tuple[float, float]:
    """(median distance from labelled points to their posed model surface, median signed depth
    offset of those points along the viewing ray), over all instances with >= 50 points."""
    pools = load_objects(samples)
    distances, depth_offsets = [], []
    for entry in read_meta(samples)["frames"]:
        frame = load_frame(samples / entry["file"])
        for k, obj_id in enumerate(frame.obj_ids):
            points = frame.points_mm[frame.labels == k].astype(np.float64)
            if len(points) < 50:
                continue
            posed = pools[int(obj_id)].points_mm.astype(np.float64) @ frame.R[k].T.astype(np.float64) + frame.t[k]
            dist, nearest = cKDTree(posed).query(points)
            rays = points / np.linalg.norm(points, axis=1, keepdims=True)
            distances.append(np.median(dist))
            depth_offsets.append(np.median(((points - posed[nearest]) * rays).sum(1)))
    return float(np.median(distances)), float(np.median(depth_offsets))


def test_sample_points_lie_on_the_ground_truth_posed_models(kept: Path) -> None:
    assert read_meta(kept)["measured_depth"] == "kept"
    distance, offset = _offsets_mm(kept)
    # Depth noise is ~1.5-3 mm at these distances; the pools are 5,000-point surface samples.
    assert distance < 4.0 and abs(offset) < 1.0, (distance, offset)  # measured 2.8 and -0.4 (smoothed: 6.0, -4.1)


def test_smoothed_depth_moved_the_points_toward_the_camera(kept: Path, tmp_path: Path) -> None:
    split = kept.parent / "split"
    smoothed = convert_split(split, tmp_path / "smoothed", LMO_MODELS, pool_points=5000, measured_depth="smoothed")
    _, offset_kept = _offsets_mm(kept)
    _, offset_smoothed = _offsets_mm(smoothed)
    assert offset_smoothed < offset_kept - 1.0, (offset_smoothed, offset_kept)


def test_resuming_a_folder_made_another_way_is_refused(kept: Path) -> None:
    before = (kept / "meta.json").read_text()
    with pytest.raises(ValueError, match="measured_depth='smoothed'.*new folder"):
        convert_split(kept.parent / "split", kept, LMO_MODELS, pool_points=5000, measured_depth="smoothed")
    assert (kept / "meta.json").read_text() == before
