"""Two gloo processes on the CPU (torchrun) train in lockstep: identical weights on both ranks."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from training.data import InfiniteDrawSampler
from training.tiny import render_tiny_samples, tiny_config
from paths import LMO_MODELS

pytestmark = pytest.mark.unit

MODELS = LMO_MODELS
ROOT = Path(__file__).resolve().parents[1]

WORKER = """
import sys
import torch
import torch.distributed as dist
from safetensors.torch import save_file
from training.config import TrainConfig
from training.trainer import run_training

torch.set_num_threads(1)
cfg = TrainConfig.model_validate_json(open(sys.argv[1]).read())
result = run_training(cfg, sys.argv[2], max_steps=int(sys.argv[3]))
rank = dist.get_rank()
params = {k: v.detach().clone().contiguous() for k, v in result.model.named_parameters()}
save_file(params, f"{sys.argv[2]}/rank{rank}.safetensors")
dist.destroy_process_group()
"""


def test_sampler_shards_the_ranks_and_resumes() -> None:
    a = InfiniteDrawSampler(10, batch_size=2, seed=0, rank=0, world_size=2)
    b = InfiniteDrawSampler(10, batch_size=2, seed=0, rank=1, world_size=2)
    first_a = [k for _, k in zip(range(5), iter(a))]
    first_b = [k for _, k in zip(range(5), iter(b))]
    assert not {k.index for k in first_a} & {k.index for k in first_b}  # one epoch, disjoint shards
    assert [k.step for k in first_a] == [0, 0, 1, 1, 2]
    later = InfiniteDrawSampler(10, batch_size=2, seed=0, rank=0, world_size=2, start_step=3)
    full = [k for _, k in zip(range(12), iter(a))]
    resumed = [k for _, k in zip(range(6), iter(later))]
    assert resumed == full[6:12]  # a resumed stream continues where step 3 starts


@pytest.mark.slow
def test_two_processes_hold_identical_weights(tmp_path: Path) -> None:
    samples = render_tiny_samples(tmp_path / "data", MODELS)
    cfg = tiny_config(samples, max_steps=4, data__val_dir=None, augment__random_erasing=True)
    (tmp_path / "cfg.json").write_text(cfg.model_dump_json())
    (tmp_path / "worker.py").write_text(WORKER)
    run_dir = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc-per-node",
            "2",
            str(tmp_path / "worker.py"),
            str(tmp_path / "cfg.json"),
            str(run_dir),
            "4",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    w0, w1 = load_file(str(run_dir / "rank0.safetensors")), load_file(str(run_dir / "rank1.safetensors"))
    assert w0.keys() == w1.keys() and len(w0) > 10
    assert all(torch.equal(w0[k], w1[k]) for k in w0), "ranks diverged"
    # Training moved the weights away from the (shared) initialisation.
    torch.manual_seed(cfg.seed)
    from fcgf6d.nets import FeaturePair

    init = dict(FeaturePair(cfg.model.net, cfg.model.shared_weights).named_parameters())
    assert any(not torch.equal(init[k].detach(), w0[k]) for k in w0)
    # Rank 0 wrote the run folder and the log.
    steps = [json.loads(line)["step"] for line in (run_dir / "train_log.jsonl").read_text().splitlines()]
    assert steps[-1] == 4 and (run_dir / "scene_net.safetensors").is_file()


def test_sync_batchnorm_conversion_keeps_the_sparse_wrapper_and_statistics() -> None:
    from fcgf6d.features import make_sparse_batch
    from fcgf6d.nets import FeaturePair, UNetConfig
    from fcgf6d.sparse import BatchNorm
    from training.tiny import TINY_NET
    from training.trainer import SparseSyncBatchNorm, convert_sync_batchnorm

    torch.manual_seed(0)
    model = FeaturePair(UNetConfig(**TINY_NET), shared=False)
    coords = torch.randint(0, 64, (2000, 3)).unique(dim=0)
    x = make_sparse_batch([coords], [torch.rand(len(coords), 3)], "cpu")
    model.train()
    model.scene_net(x)  # move the running statistics away from their initial values
    model.eval()
    want = model.scene_net(x).feats
    n_bn = sum(isinstance(m, BatchNorm) for m in model.modules())
    convert_sync_batchnorm(model)
    assert sum(isinstance(m, SparseSyncBatchNorm) for m in model.modules()) == n_bn > 0
    assert not any(type(m) is BatchNorm for m in model.modules())
    assert torch.allclose(model.scene_net(x).feats, want, atol=1e-6)  # eval mode needs no process group
