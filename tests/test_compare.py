"""b23d compare: two runs' evals paired by step, and the one-sided Wilcoxon test on the pairs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from b23d.cli import main as b23d_main
from b23d.compare import compare_runs
from b23d.evaluate import EvaluationResult
from b23d.metrics import PairMetrics, aggregate


def _pair(registered: bool, inlier_ratio: float, patch_inlier_ratio: float | None) -> PairMetrics:
    return PairMetrics(
        inlier_ratio=inlier_ratio,
        feature_matched=inlier_ratio >= 0.1,
        num_correspondences=50,
        pose_success=True,
        rmse=0.05 if registered else 0.5,
        registered=registered,
        rre=1.0,
        rte=0.02,
        patch_inlier_ratio=patch_inlier_ratio,
    )


def _write_eval(path: Path, run: str, step: int, registered: list[bool], inliers: list[float]) -> Path:
    """An eval JSON as ``b23d eval --json`` writes it (EvaluationResult.to_dict), two scenes."""
    pairs = [
        (f"scene-{k % 2}", _pair(r, ir, None if k == 0 else ir + 0.1))
        for k, (r, ir) in enumerate(zip(registered, inliers, strict=True))
    ]
    result = EvaluationResult(
        summary=aggregate(pairs),
        pairs=pairs,
        checkpoint=f"runs/x/{run}/checkpoints/step-{step:07d}.pt",
        split="test",
        pose_failures=[""] * len(pairs),
        seconds=[0.1] * len(pairs),
    )
    path.write_text(json.dumps(result.to_dict()))
    return path


def _runs(tmp_path: Path, better: bool, steps=(500, 1000, 1500)) -> tuple[list[Path], list[Path]]:
    rng = np.random.default_rng(0)
    count = 40
    files_a, files_b = [], []
    for step in steps:
        base = rng.uniform(0.0, 0.5, count)
        lift = 0.2 if better else 0.0
        files_b.append(
            _write_eval(
                tmp_path / f"b-{step}.json", "BL", step, (rng.random(count) < 0.3).tolist(), base.tolist()
            )
        )
        files_a.append(
            _write_eval(
                tmp_path / f"a-{step}.json",
                "full",
                step,
                (rng.random(count) < (0.3 + 2 * lift)).tolist(),
                (base + lift + rng.normal(0, 0.01, count)).tolist(),
            )
        )
    return files_a, files_b


def test_a_consistently_better_run_is_significant_and_an_equal_one_is_not(tmp_path: Path) -> None:
    files_a, files_b = _runs(tmp_path, True)
    result = {m.metric: m for m in compare_runs(files_a, files_b, "full", "BL").metrics}
    assert result["IR"].steps == [500, 1000, 1500]
    assert result["IR"].steps_a_at_least_b == 3
    assert result["IR"].p_greater is not None and result["IR"].p_greater < 1e-6
    assert result["IR"].mean_difference == pytest.approx(0.2, abs=0.01)
    assert result["PIR"].pairs == 39  # the pair without a PIR is left out
    assert result["RR"].p_greater is not None and result["RR"].p_greater < 0.01

    # The same files as A and B: no pair differs, no p-value.
    same = {m.metric: m for m in compare_runs(files_b, files_b).metrics}
    assert same["IR"].nonzero == 0 and same["IR"].p_greater is None
    assert same["RR"].steps_a_at_least_b == 3


def test_reversed_runs_are_not_significant(tmp_path: Path) -> None:
    files_a, files_b = _runs(tmp_path, True)
    reversed_result = {m.metric: m for m in compare_runs(files_b, files_a).metrics}
    assert reversed_result["IR"].p_greater > 0.99
    assert reversed_result["IR"].steps_a_at_least_b == 0


def test_cli_prints_the_table_and_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    files_a, files_b = _runs(tmp_path, True, steps=(500, 1000))
    out = tmp_path / "compare.json"
    argv = ["compare", "--a", *map(str, files_a), "--b", *map(str, files_b), "--names", "full", "BL"]
    assert b23d_main([*argv, "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "full >= BL at 2 of 2 steps" in printed and "one-sided Wilcoxon p" in printed
    written = json.loads(out.read_text())
    assert [m["metric"] for m in written["metrics"]] == ["RR", "IR", "PIR"]


def test_bad_inputs_get_one_line_naming_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    files_a, files_b = _runs(tmp_path, False, steps=(500, 1000))
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    assert b23d_main(["compare", "--a", str(broken), "--b", str(files_b[0])]) == 1
    assert str(broken) in capsys.readouterr().err

    # Steps that do not match.
    assert b23d_main(["compare", "--a", str(files_a[0]), "--b", str(files_b[1])]) == 1
    assert "compare the same steps" in capsys.readouterr().err

    # Different pairs at the same step.
    other = json.loads(files_b[0].read_text())
    other["pairs"] = other["pairs"][:-1]
    shorter = tmp_path / "shorter.json"
    shorter.write_text(json.dumps(other))
    assert b23d_main(["compare", "--a", str(files_a[0]), "--b", str(shorter)]) == 1
    assert "scored other pairs" in capsys.readouterr().err

    # A checkpoint name without a step.
    unnamed = json.loads(files_a[0].read_text())
    unnamed["checkpoint"] = "assets/trained.safetensors"
    nostep = tmp_path / "nostep.json"
    nostep.write_text(json.dumps(unnamed))
    assert b23d_main(["compare", "--a", str(nostep), "--b", str(files_b[0])]) == 1
    assert "names no training step" in capsys.readouterr().err
