"""A few training steps on a tiny rendered split learn; resuming continues from the saved step."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch
from safetensors.torch import load_file

from training.checkpoint import latest_checkpoint, load_run
from training.config import load_config
from training.tiny import render_tiny_samples, tiny_config
from training.trainer import learning_rate, run_training
from training.train import parse_overrides
from paths import LMO_MODELS

pytestmark = pytest.mark.unit

MODELS = LMO_MODELS


@pytest.fixture(scope="session")
def tiny_samples(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One rendered scene (4 frames, 320 x 240, three objects) in the samples format."""
    return render_tiny_samples(tmp_path_factory.mktemp("tiny"), MODELS)


def _records(run_dir: Path, kind: str) -> list[dict[str, Any]]:
    lines = (run_dir / "train_log.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == kind]


@pytest.mark.slow
def test_training_lowers_the_loss_and_raises_the_correct_match_share(tiny_samples: Path, tmp_path: Path) -> None:
    torch.set_num_threads(1)
    cfg = tiny_config(tiny_samples, max_steps=120, log__log_every=20, log__val_pairs=16, log__val_whole_scene=True)
    result = run_training(cfg, tmp_path / "run")
    train_log, val_log = _records(result.run_dir, "train"), _records(result.run_dir, "val")
    assert result.step == 120 and [r["step"] for r in val_log] == [0, 120]
    assert train_log[-1]["loss"] < 0.8 * train_log[0]["loss"]
    untrained, trained = val_log[0]["val_share"], val_log[-1]["val_share"]
    assert trained > 3 * max(untrained, val_log[0]["val_chance"]), (untrained, trained)
    assert val_log[-1]["val_scene_chance"] < val_log[-1]["val_chance"]  # whole scenes: more clutter
    # The run folder: both networks, the config, the log; loadable for publishing.
    for name in ("scene_net.safetensors", "object_net.safetensors", "config.json", "config.yaml"):
        assert (result.run_dir / name).is_file()
    cfg_back, model = load_run(result.run_dir)
    assert cfg_back == cfg
    want = result.model.scene_net.state_dict()
    assert all(torch.equal(v, want[k]) for k, v in model.scene_net.state_dict().items())


@pytest.mark.slow
def test_hardest_contrastive_trains_too(tiny_samples: Path, tmp_path: Path) -> None:
    torch.set_num_threads(1)
    cfg = tiny_config(tiny_samples, max_steps=15, loss__kind="hardest_contrastive", model__normalize_features=False, optim__lr=1e-3)
    result = run_training(cfg, tmp_path / "run")
    train_log = _records(result.run_dir, "train")
    assert train_log[-1]["loss"] < train_log[0]["loss"]
    assert train_log[0]["positives"] > 0 and train_log[0]["neg_obj"] > 0


@pytest.mark.slow
def test_resume_continues_from_the_saved_step(tiny_samples: Path, tmp_path: Path) -> None:
    torch.set_num_threads(1)
    cfg = tiny_config(
        tiny_samples, max_steps=6, log__checkpoint_every=3, data__val_dir=None, augment__random_erasing=True, optim__optimizer="adam"
    )
    straight = run_training(cfg, tmp_path / "straight")
    first = run_training(cfg, tmp_path / "split", max_steps=3)
    assert first.step == 3 and latest_checkpoint(tmp_path / "split") is not None
    second = run_training(cfg, tmp_path / "split", resume=True)
    assert second.step == 6
    steps = [r["step"] for r in _records(tmp_path / "split", "train")]
    assert steps == sorted(steps) and steps[-1] == 6 and 6 not in steps[:-1]
    # Same data stream, negatives, learning rates and optimiser state: the same weights.
    a = load_file(str(tmp_path / "straight" / "scene_net.safetensors"))
    b = load_file(str(tmp_path / "split" / "scene_net.safetensors"))
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a), "resumed run diverged"
    assert straight.step == 6


def test_warm_start_loads_the_given_weights_and_refuses_another_architecture(tiny_samples: Path, tmp_path: Path) -> None:
    torch.set_num_threads(1)
    cfg = tiny_config(tiny_samples, max_steps=2, data__val_dir=None)
    source = run_training(cfg, tmp_path / "source")
    # Zero steps of a warm-started run: its deliverables are exactly the source's weights.
    warm_cfg = tiny_config(tiny_samples, max_steps=2, data__val_dir=None, seed=7, model__init_from=str(source.run_dir))
    warm = run_training(warm_cfg, tmp_path / "warm", max_steps=0)
    cold = run_training(tiny_config(tiny_samples, max_steps=2, data__val_dir=None, seed=7), tmp_path / "cold", max_steps=0)
    for name in ("scene_net", "object_net"):
        a = load_file(str(source.run_dir / f"{name}.safetensors"))
        b = load_file(str(warm.run_dir / f"{name}.safetensors"))
        c = load_file(str(cold.run_dir / f"{name}.safetensors"))
        assert all(torch.equal(a[k], b[k]) for k in a)
        assert not all(torch.equal(a[k], c[k]) for k in a)  # seed 7 alone gives other weights
    wider = tiny_config(
        tiny_samples,
        max_steps=2,
        data__val_dir=None,
        model__init_from=str(source.run_dir),
        model__net__out_channels=cfg.model.net.out_channels * 2,
    )
    with pytest.raises(ValueError, match="does not fit model.net"):
        run_training(wider, tmp_path / "wider", max_steps=0)
    with pytest.raises(FileNotFoundError, match="init_from"):
        run_training(
            tiny_config(tiny_samples, max_steps=2, data__val_dir=None, model__init_from=str(tmp_path / "nowhere")),
            tmp_path / "x",
            max_steps=0,
        )


def test_learning_rate_schedules() -> None:
    from training.config import OptimConfig

    cos = OptimConfig(lr=1e-3, lr_min=1e-4, schedule="cosine", warmup_steps=10)
    assert learning_rate(0, cos, 110) == pytest.approx(1e-4)
    assert learning_rate(10, cos, 110) == pytest.approx(1e-3)
    assert learning_rate(110, cos, 110) == pytest.approx(1e-4)
    exp = OptimConfig(lr=1e-3, schedule="exponential", gamma=0.5, decay_steps=10)
    assert learning_rate(20, exp, 100) == pytest.approx(2.5e-4)


def test_shipped_configs_validate() -> None:
    root = Path(__file__).resolve().parents[1] / "training" / "configs"
    for name in ("demo.yaml", "lmo.yaml", "ycbv.yaml"):
        cfg = load_config(root / name)
        assert cfg.model.net.in_channels == (3 if cfg.data.use_rgb else 1)
    lmo = load_config(root / "lmo.yaml")
    assert (lmo.data.voxel_mm, lmo.data.scene_points, lmo.data.object_points, lmo.batch_size) == (2.0, 50_000, 4096, 8)
    assert lmo.model.net.arch == "MinkUNet34" and lmo.loss.kind == "hardest_contrastive"
    geo = load_config(root / "demo.yaml", parse_overrides(["data.use_rgb=false"]))
    assert geo.model.net.in_channels == 1
    with pytest.raises(ValueError, match="unknown|Extra"):
        load_config(root / "demo.yaml", {"loss": {"knd": "infonce"}})


def test_pairs_are_cropped_seeded_and_mined_within_tau_p(tiny_samples: Path) -> None:
    import numpy as np

    from fcgf6d.geometry import transform_points
    from training.data import DrawKey, PairDataset

    cfg = tiny_config(tiny_samples, augment__random_erasing=True, augment__erase_prob=1.0, data__use_rgb=False)
    ds = PairDataset(tiny_samples, cfg, seed=5)
    key = DrawKey(0, epoch=2, step=7)
    a, b, c = ds[key], ds[key], ds[DrawKey(0, epoch=3, step=7)]
    assert np.array_equal(a.scene_coords, b.scene_coords) and np.array_equal(a.positives, b.positives)
    assert not np.array_equal(a.obj_points_mm, c.obj_points_mm)  # a new epoch draws afresh
    assert a.obj_feats.shape == (len(a.obj_coords), 1) and np.all(a.obj_feats == 1.0)
    pool = ds.pools[a.obj_id]
    centre = transform_points(pool.centre_mm[None].astype(np.float64), a.R, a.t)[0]
    assert np.all(np.linalg.norm(a.scene_points_mm - centre, axis=1) <= 0.75 * a.diameter_mm + 1e-3)
    obj_cam = transform_points(a.obj_points_mm.astype(np.float64), a.R, a.t)
    dist = np.linalg.norm(obj_cam[a.positives[:, 0]] - a.scene_points_mm[a.positives[:, 1]], axis=1)
    assert len(a.positives) > 20 and np.all(dist < cfg.mining.tau_p_mm)
    assert np.all(a.instance_mask[a.positives[:, 1]])
    assert np.array_equal(a.scene_coords, np.floor(a.scene_points_mm / cfg.data.voxel_mm).astype(np.int32))
    # Erasing (probability 1) left a hole around one object point: without it there are more voxels.
    plain = PairDataset(tiny_samples, tiny_config(tiny_samples, data__use_rgb=False), seed=5)[key]
    assert len(a.scene_coords) < len(plain.scene_coords)


def test_yaml_off_is_the_safety_mode_off(tmp_path: Path) -> None:
    path = tmp_path / "cfg.yaml"
    path.write_text("data:\n  train_dir: x\nmining:\n  safety: off\n")
    assert load_config(path).mining.safety == "off"


def test_crop_curriculum_grows_linearly(tiny_samples: Path) -> None:
    cfg = tiny_config(tiny_samples, data__crop_factor_start=0.5, data__crop_factor=1.5, data__curriculum_steps=100)
    assert [cfg.data.crop_factor_at(s) for s in (0, 50, 100, 500)] == pytest.approx([0.5, 1.0, 1.5, 1.5])
    with pytest.raises(ValueError, match="crop"):
        tiny_config(tiny_samples, data__crop=False, data__crop_factor_start=0.5)


def test_crop_jitter_moves_the_crop_centre_within_its_ball(tiny_samples: Path) -> None:
    """With `augment.crop_jitter` the crop sphere is centred up to that many diameters from the
    object's centre, as run-time crops are: the points reach past the centred radius but never
    past radius + jitter; validation pairs (no augmentation) stay centred."""
    import numpy as np

    from fcgf6d.geometry import transform_points
    from training.data import DrawKey, PairDataset

    jitter = 0.3
    ds = PairDataset(tiny_samples, tiny_config(tiny_samples, augment__crop_jitter=jitter), seed=5)
    reach = []
    for step in range(12):
        pair = ds[DrawKey(0, epoch=0, step=step)]
        centre = transform_points(ds.pools[pair.obj_id].centre_mm[None].astype(np.float64), pair.R, pair.t)[0]
        reach.append(np.linalg.norm(pair.scene_points_mm - centre, axis=1).max() / pair.diameter_mm)
    assert max(reach) <= 0.75 + jitter + 1e-6 and max(reach) > 0.75 + 0.05, reach
    assert len(ds[DrawKey(0, epoch=0, step=0)].positives) > 0
    plain = PairDataset(tiny_samples, tiny_config(tiny_samples, augment__crop_jitter=jitter), seed=5, augment=False)
    pair = plain[DrawKey(0, epoch=0, step=0)]
    centre = transform_points(plain.pools[pair.obj_id].centre_mm[None].astype(np.float64), pair.R, pair.t)[0]
    assert np.linalg.norm(pair.scene_points_mm - centre, axis=1).max() <= 0.75 * pair.diameter_mm + 1e-3
    with pytest.raises(ValueError, match="crop_jitter"):
        tiny_config(tiny_samples, augment__crop_jitter=-0.1)


def test_view_roll_turns_the_crop_about_its_line_of_sight_and_the_pose_with_it(tiny_samples: Path) -> None:
    """`augment.view_roll_deg` rolls the cropped scene about the line through the camera and the
    crop centre: every point keeps its distance from the camera (so the crop shows what a rolled
    camera would see), the returned pose still puts the object on its positives, and the crop
    is a turned copy of the unrolled one, not the same points."""
    import numpy as np

    from fcgf6d.geometry import transform_points
    from training.data import DrawKey, PairDataset

    # Erasing off, so both draws keep the same points before the roll.
    base = dict(augment__random_erasing=False, augment__color_jitter=False)
    rolled_ds = PairDataset(tiny_samples, tiny_config(tiny_samples, augment__view_roll_deg=180.0, **base), seed=5)
    plain_ds = PairDataset(tiny_samples, tiny_config(tiny_samples, **base), seed=5)
    turned = []
    for step in range(4):
        key = DrawKey(step, epoch=0, step=step)
        rolled, plain = rolled_ds[key], plain_ds[key]
        obj_cam = transform_points(rolled.obj_points_mm.astype(np.float64), rolled.R, rolled.t)
        dist = np.linalg.norm(obj_cam[rolled.positives[:, 0]] - rolled.scene_points_mm[rolled.positives[:, 1]], axis=1)
        assert len(rolled.positives) > 20 and np.all(dist < rolled_ds.cfg.mining.tau_p_mm)
        ranges = np.sort(np.linalg.norm(rolled.scene_points_mm, axis=1))
        plain_ranges = np.sort(np.linalg.norm(plain.scene_points_mm, axis=1))
        # Voxelising after the roll keeps other representatives: compare the spread of ranges.
        assert abs(ranges.mean() - plain_ranges.mean()) < 2.0 and abs(ranges.max() - plain_ranges.max()) < 5.0
        assert np.allclose(np.linalg.norm(rolled.t), np.linalg.norm(plain.t), atol=1e-3)
        turned.append(np.degrees(np.arccos(np.clip((np.trace(rolled.R.T @ plain.R) - 1) / 2, -1, 1))))
    assert max(turned) > 20.0, turned
    # A whole scene rolls about the optical axis: the pose's depth stays, its image position turns.
    whole = PairDataset(tiny_samples, tiny_config(tiny_samples, augment__view_roll_deg=180.0, data__crop=False, **base), seed=5)
    whole_plain = PairDataset(tiny_samples, tiny_config(tiny_samples, data__crop=False, **base), seed=5)
    pair, ref = whole[DrawKey(0, 0, 0)], whole_plain[DrawKey(0, 0, 0)]
    assert np.isclose(pair.t[2], ref.t[2], atol=1e-3) and np.isclose(np.hypot(*pair.t[:2]), np.hypot(*ref.t[:2]), atol=1e-3)
    assert not np.allclose(pair.R, ref.R, atol=1e-2) and len(pair.positives) > 20
    with pytest.raises(ValueError, match="view_roll_deg"):
        tiny_config(tiny_samples, augment__view_roll_deg=200.0)


def test_object_rotation_turns_the_input_and_the_pose_compensates(tiny_samples: Path) -> None:
    """`augment.object_rotation_prob` 1 gives the object tower its points in a random turn; the
    returned pose turns back, so the posed object lies where it did and its positives hold."""
    import numpy as np

    from fcgf6d.geometry import transform_points
    from training.data import DrawKey, PairDataset

    cfg = tiny_config(tiny_samples, augment__object_rotation_prob=1.0, augment__random_erasing=False)
    ds = PairDataset(tiny_samples, cfg, seed=5)
    plain = PairDataset(tiny_samples, tiny_config(tiny_samples, augment__random_erasing=False), seed=5, augment=False)
    key = DrawKey(1, epoch=0, step=0)
    pair, ref = ds[key], plain[key]
    assert not np.allclose(pair.R, ref.R, atol=1e-2)
    assert np.allclose(pair.t, ref.t)
    obj_cam = transform_points(pair.obj_points_mm.astype(np.float64), pair.R, pair.t)
    dist = np.linalg.norm(obj_cam[pair.positives[:, 0]] - pair.scene_points_mm[pair.positives[:, 1]], axis=1)
    assert len(pair.positives) > 20 and np.all(dist < cfg.mining.tau_p_mm)
    # The posed object's centre of mass is where the unturned object's is (same surface pool).
    assert np.linalg.norm(obj_cam.mean(0) - transform_points(ref.obj_points_mm.astype(np.float64), ref.R, ref.t).mean(0)) < 3.0


def test_several_samples_folders_train_as_one(tiny_samples: Path, tmp_path: Path) -> None:
    """`data.train_dir` may list folders: their pairs follow each other, and a folder made from
    other objects is refused by name."""
    import shutil

    import numpy as np

    from training.data import DrawKey, PairDataset

    one = PairDataset(tiny_samples, tiny_config(tiny_samples), seed=5)
    cfg = tiny_config(tiny_samples, data__train_dir=[str(tiny_samples), str(tiny_samples)])
    both = PairDataset(cfg.data.train_dir, cfg, seed=5)
    assert len(both) == 2 * len(one)
    assert both.items[len(one)][1] == one.items[0][1] and both.files[both.items[len(one)][0]] == one.files[one.items[0][0]]
    frame = both._frame(both.items[len(one)][0])
    assert np.array_equal(frame.points_mm, one._frame(one.items[0][0]).points_mm)
    assert len(both[DrawKey(len(one), 0, 0)].positives) > 0
    other = tmp_path / "other"
    shutil.copytree(tiny_samples, other)
    table = json.loads((other / "objects.json").read_text())
    table[0]["diameter_mm"] += 10.0
    (other / "objects.json").write_text(json.dumps(table))
    with pytest.raises(ValueError, match="differ from"):
        PairDataset([tiny_samples, other], cfg, seed=5)
