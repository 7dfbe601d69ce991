"""training.diagnose: failure kinds and the comparison of search variants."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from training.diagnose import compare_variants, main
from training.evaluate import PoseRecord

pytestmark = pytest.mark.unit


def _record(obj_id: int, success: bool, confidence: float, scene_id: int = 0) -> PoseRecord:
    return PoseRecord(scene_id, 0, obj_id, 1.0, True, 1.0, 1.0, success, 5.0, 1.0, confidence, 0.5, 1.0)


def test_retry_policy_takes_the_most_confident_answer_only_where_the_base_doubts() -> None:
    base = [_record(1, True, 0.9), _record(5, False, 0.2), _record(6, False, 0.8), _record(8, True, 0.3)]
    other = [_record(1, False, 0.95), _record(5, True, 0.6), _record(6, True, 0.9), _record(8, False, 0.7)]
    cmp = compare_variants({"base": base, "other": other}, retry_below=0.5)
    # 1: base confident, kept although `other` is more confident; 5: doubtful, `other` wins and is
    # right; 6: base confident and wrong, kept; 8: doubtful, `other` is more confident but wrong.
    np.testing.assert_array_equal(cmp.retry_policy(), [True, True, False, False])
    rows = {row["run"]: row for row in cmp.rows()}
    assert rows["base"]["success"] == 0.5 and rows["retry < 0.5"]["success"] == 0.5
    assert rows["oracle (any run)"]["success"] == 1.0 and rows["base"]["doubtful"] == 2
    with pytest.raises(ValueError, match="different instances"):
        compare_variants({"base": base, "other": other[::-1]}, 0.5)
    with pytest.raises(ValueError, match="first run must be 'base'"):
        compare_variants({"other": other}, 0.5)


@pytest.mark.slow
def test_diagnose_cli_on_a_rendered_split(one_frame_split: Path, tmp_path: Path) -> None:
    out = tmp_path / "diagnose.json"
    variants = {"same": {}, "seed1": {"seed": 1, "ransac_iterations": 500}}
    assert main(["--split", str(one_frame_split), "--variants", json.dumps(variants), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    failures = {row["object"]: row for row in result["failures"]}
    per_object = [row for name, row in failures.items() if name != "all"]
    assert failures["all"]["instances"] == sum(row["instances"] for row in per_object) > 0
    assert failures["all"]["failures"] == sum(row["failures"] for row in per_object)
    assert all(row["gross"] <= row["failures"] and row["confident"] <= row["failures"] for row in per_object)
    rows = {row["run"]: row for row in result["variants"]["rows"]}
    # No settings over the checkpoint's: the same poses as the base run, instance for instance.
    assert rows["same"]["success"] == rows["base"]["success"]
    assert rows["oracle (any run)"]["success"] >= max(rows[k]["success"] for k in ("base", "same", "seed1"))
    assert result["variants"]["settings"]["seed1"] == {"seed": 1, "ransac_iterations": 500}


def test_diagnose_refuses_bad_variants(one_frame_split: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for bad, message in (('{"base": {}}', "'base' is the checkpoint's"), ('{"x": {"hypotheses": 0}}', "hypotheses"), ("[1]", "want")):
        with pytest.raises(SystemExit) as exc:
            main(["--split", str(one_frame_split), "--variants", bad])
        assert exc.value.code == 2
        assert message in capsys.readouterr().err
