"""Where a model's poses fail, and whether another search would rescue them.

    python -m training.diagnose --model lmo@production --split data/lmo_calib --prior gt \\
        --variants '{"10k": {"ransac_iterations": 10000, "seed": 1}, "top16": {"matching_top_k": 16}}'

Runs `training.evaluate`'s estimator once with the checkpoint's settings and prints its failures
(ADD(S) >= 0.1 d) by object: how many are gross (>= 0.3 d), how many on instances less than 70 %
visible, how many confident (>= the checkpoint's threshold), and how many are turned by more than
120 degrees (a flip, not a drift). With ``--variants`` each named settings set runs too (a
variant's ``seed`` also redraws the crop voxelisation). The second table gives each run's
"success" (the share of instances with ADD(S) < 0.1 d, not the per-object mean that
`training.evaluate` reports); that of a "retry" policy (where the base answers below
``--retry-below`` confidence, the most confident answer of the base and every variant); and
how many any variant gets right (the oracle).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fcgf6d.bundle import ModelBundle
from fcgf6d.estimator import EstimatorConfig
from fcgf6d.estimator_config import parse_estimator_settings
from fcgf6d.metrics import format_table
from model_store import ModelStore, default_root
from training.evaluate import PoseRecord, Prior, evaluate_bundle, load_bundle_from_store

__all__ = ["VariantComparison", "compare_variants", "failure_rows", "main"]

GROSS = 0.3  # x diameter: far beyond what a better refinement would fix
FLIP_DEG = 120.0


def _error_d(bundle: ModelBundle, record: PoseRecord) -> float:
    return record.add_or_adds_mm / bundle.objects[record.obj_id].diameter_mm


def failure_rows(bundle: ModelBundle, records: list[PoseRecord], threshold: float) -> list[dict[str, Any]]:
    """Per object (and "all"): instances, failures and the failures' kinds (see the module doc)."""
    rows = []
    for oid in sorted({r.obj_id for r in records}) + [None]:
        mine = [r for r in records if oid is None or r.obj_id == oid]
        bad = [r for r in mine if not r.success]
        rows.append(
            {
                "object": bundle.objects[oid].name if oid is not None else "all",
                "instances": len(mine),
                "failures": len(bad),
                "gross": sum(_error_d(bundle, r) >= GROSS for r in bad),
                "visib < 0.7": sum(r.visib_fract < 0.7 for r in bad),
                "confident": sum(r.confidence >= threshold for r in bad),
                f"rre > {FLIP_DEG:.0f}": sum(r.found and r.rre_deg > FLIP_DEG for r in bad),
                "not found": sum(not r.found for r in bad),
            }
        )
    return rows


@dataclass
class VariantComparison:
    """Success per instance of the base run and of each variant, and the two combined policies."""

    names: list[str]  # "base" first
    success: np.ndarray  # (V, N) bool
    confidence: np.ndarray  # (V, N) float
    retry_below: float

    def retry_policy(self) -> np.ndarray:
        """(N,) bool: the base answer, or the most confident of all where the base is doubtful."""
        best = self.success[self.confidence.argmax(axis=0), np.arange(self.success.shape[1])]
        return np.where(self.confidence[0] < self.retry_below, best, self.success[0])

    def rows(self) -> list[dict[str, Any]]:
        """One row per run, then the retry policy and the oracle."""
        doubtful = self.confidence[0] < self.retry_below
        outcomes = [
            *zip(self.names, self.success),
            (f"retry < {self.retry_below:g}", self.retry_policy()),
            ("oracle (any run)", self.success.any(axis=0)),
        ]
        return [
            {"run": name, "success": float(s.mean()), "right where base doubtful": int(s[doubtful].sum()), "doubtful": int(doubtful.sum())}
            for name, s in outcomes
        ]


def compare_variants(runs: dict[str, list[PoseRecord]], retry_below: float) -> VariantComparison:
    """Line up the records of several runs over the same split ("base" first).

    Raises:
        ValueError: the runs did not score the same instances in the same order.
    """
    names = list(runs)
    if not names or names[0] != "base":
        raise ValueError(f"the first run must be 'base', got {names}")
    keys = [[(r.scene_id, r.im_id, r.obj_id) for r in records] for records in runs.values()]
    if any(k != keys[0] for k in keys[1:]):
        raise ValueError("the runs scored different instances; compare runs over one split and prior")
    success = np.array([[r.success for r in records] for records in runs.values()], dtype=bool).reshape(len(names), -1)
    confidence = np.array([[r.confidence for r in records] for records in runs.values()], dtype=float).reshape(len(names), -1)
    return VariantComparison(names, success, confidence, retry_below)


def _parse_variants(text: str) -> dict[str, dict[str, Any]]:
    variants = json.loads(text)
    if not isinstance(variants, dict) or not all(isinstance(v, dict) for v in variants.values()):
        raise ValueError('want {"name": {settings}, ...}')
    if "base" in variants:
        raise ValueError("'base' is the checkpoint's own settings; name the variant otherwise")
    return {name: parse_estimator_settings(json.dumps(settings)) for name, settings in variants.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.diagnose", description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="lmo@production", help="NAME@REF in the model store")
    parser.add_argument("--store", default=None, help="model store root (default: the bundled store)")
    parser.add_argument("--split", required=True, help="BOP split folder")
    parser.add_argument("--prior", choices=["none", "gt"], default="gt")
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--variants", default="{}", help='JSON {"name": {estimator settings}, ...}')
    parser.add_argument("--retry-below", type=float, default=0.5, help="base confidence below which to retry")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--json", type=Path, default=None, help="write both tables here")
    args = parser.parse_args(argv)
    try:
        variants = _parse_variants(args.variants)
    except ValueError as exc:
        parser.error(f"--variants: {exc}")
    if args.threads:
        torch.set_num_threads(args.threads)
    bundle = load_bundle_from_store(ModelStore(args.store or default_root()), args.model, "cpu")
    prior: Prior = args.prior
    base = evaluate_bundle(bundle, args.split, None, prior=prior, max_frames=args.max_frames)
    threshold = float((bundle.manifest.get("confidence") or {}).get("threshold", 0.5))
    failures = failure_rows(bundle, base.records, threshold)
    print(f"{bundle.name}@{bundle.version} on {args.split}: failures (ADD(S) >= 0.1 d) by kind; confident = confidence >= {threshold:.2f}")
    print(format_table(failures, fmt="markdown"))
    result: dict[str, Any] = {"model": f"{bundle.name}@{bundle.version}", "split": str(args.split), "failures": failures}
    if variants:
        runs = {"base": base.records}
        for name, settings in variants.items():
            runs[name] = evaluate_bundle(
                bundle, args.split, EstimatorConfig.model_validate(settings), prior=prior, max_frames=args.max_frames
            ).records
        rows = compare_variants(runs, args.retry_below).rows()
        print()
        print(format_table(rows, fmt="markdown"))
        result["variants"] = {"settings": variants, "rows": rows}
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
