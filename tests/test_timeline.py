"""python -m viz timeline: a run trained here, read back checkpoint by checkpoint; the cache; bad folders."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from viz.__main__ import main as viz_main
from viz.analysis import timeline
from viz.analysis.atlas import STAGES
from viz.analysis.timeline import TimelineCache, TimelineSettings, measure_run, training_losses

pytest_plugins = ["tests.support.viz"]
pytestmark = pytest.mark.usefixtures("single_thread")


def test_a_trained_run_reads_back_one_row_per_checkpoint_then_from_the_cache(
    tiny_run, tiny_prepared, tmp_path, monkeypatch, capsys
):
    out, cache = tmp_path / "timeline.json", tmp_path / "cache"
    argv = ["timeline", "--run", str(tiny_run), "--data", str(tiny_prepared), "--split", "test"]
    argv += ["--pairs", "3", "--cache", str(cache), "--out", str(out)]
    assert viz_main(argv) == 0
    payload = json.loads(out.read_text())
    (only,) = payload["runs"]
    assert only["name"] == "run" and not only["errors"]
    rows = only["rows"]
    assert [r["step"] for r in rows] == [2, 4]
    for row in rows:
        assert row["pairs"] == 3 and sum(row["atlas"].values()) == 3
        assert set(row["atlas"]) == {str(s) for s in STAGES}
        for meter in (row["fine"], row["coarse"]):
            assert all(-1.0 <= meter[k] <= 1.0 for k in ("pixel_pixel", "point_point", "pixel_point"))
        for name in ("ir", "fmr", "rr"):
            assert 0.0 <= row[name] <= 1.0
        assert row["mmd"] is not None and row["mmd"] >= 0.0
        # The losses beside the row are the run's own, averaged over the records up to its step.
        logged = [json.loads(line) for line in (tiny_run / "metrics.jsonl").read_text().splitlines()]
        expected = np.mean([r["loss"] for r in logged if r["step"] <= row["step"]])
        assert row["loss_steps"] == row["step"] and row["losses"]["loss"] == pytest.approx(expected)
    assert rows[0]["sha256"] != rows[1]["sha256"]
    assert "step" in capsys.readouterr().out

    # A rerun measures nothing: every row comes from the cache, equal to the first.
    def refuse(*args, **kwargs):
        raise AssertionError("measured again")

    monkeypatch.setattr(timeline, "measure_checkpoint", refuse)
    again = tmp_path / "again.json"
    assert viz_main(argv[:-1] + [str(again)]) == 0
    assert json.loads(again.read_text())["runs"][0]["rows"] == rows


def test_a_new_checkpoint_is_the_only_one_measured(tiny_run, tiny_prepared, tmp_path, monkeypatch):
    settings = TimelineSettings(split="test", pairs=2)
    cache = TimelineCache(tmp_path / "cache", tiny_prepared, settings)
    copy = tmp_path / "run"
    shutil.copytree(tiny_run, copy)
    (copy / "checkpoints" / "step-0000004.pt").unlink()
    first = measure_run(copy, tiny_prepared, settings, cache=cache)
    assert [r.step for r in first.rows] == [2]
    shutil.copyfile(tiny_run / "checkpoints" / "step-0000004.pt", copy / "checkpoints" / "step-0000004.pt")
    measured = []
    real = timeline.measure_checkpoint

    def counting(path, *args, **kwargs):
        measured.append(path.name)
        return real(path, *args, **kwargs)

    monkeypatch.setattr(timeline, "measure_checkpoint", counting)
    second = measure_run(copy, tiny_prepared, settings, cache=cache)
    assert measured == ["step-0000004.pt"] and [r.step for r in second.rows] == [2, 4]


def test_the_mmd_is_viz_gaps_for_the_same_pairs(viz_checkpoints, tiny_prepared):
    from viz.analysis.gap import GapSettings, analyse_checkpoint

    row = timeline.measure_checkpoint(
        viz_checkpoints[1], tiny_prepared, TimelineSettings(split="test", pairs=3)
    )
    gap = analyse_checkpoint(viz_checkpoints[1], tiny_prepared, GapSettings(split="test", pairs=3))
    assert row.mmd == pytest.approx(gap.mmd, rel=1e-5)


def test_training_losses_average_the_window_and_skip_cut_lines(tmp_path):
    metrics = tmp_path / "metrics.jsonl"
    lines = [json.dumps({"step": s, "loss": float(s), "fine": 2.0 * s}) for s in range(1, 101)]
    metrics.write_text("\n".join(lines[:60]) + '\n{"step": 61, "lo\n' + "\n".join(lines[61:]) + "\n")
    found = training_losses(metrics, [10, 100, 200], window=5)
    assert found[10] == ({"loss": 8.0, "fine": 16.0}, 5)  # steps 6..10
    assert found[100][0]["loss"] == pytest.approx(98.0)  # 96..100
    assert 200 not in found  # no record within the window before it
    assert training_losses(tmp_path / "none.jsonl", [1]) == {}


def test_bad_run_folders_get_one_line_and_a_truncated_checkpoint_is_one_row_missing(
    tiny_run, tiny_prepared, tmp_path, capsys
):
    empty = tmp_path / "empty"
    (empty / "checkpoints").mkdir(parents=True)
    junk = tmp_path / "junk"
    (junk / "checkpoints").mkdir(parents=True)
    (junk / "checkpoints" / "step-final.pt").write_text("not a checkpoint")
    for folder, says in ((empty, "no step-<n>.pt checkpoints"), (junk, "1 other files there"),
                         (tmp_path / "nowhere", "not a folder")):  # fmt: skip
        argv = ["timeline", "--run", str(folder), "--data", str(tiny_prepared), "--split", "test"]
        assert viz_main([*argv, "--out", str(tmp_path / "t.json")]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0] and str(folder) in err[0]
    assert not (tmp_path / "t.json").exists()

    # A checkpoint cut mid-copy: its row is missing with one line naming it; the other still measured.
    broken = tmp_path / "broken"
    shutil.copytree(tiny_run, broken)
    cut = broken / "checkpoints" / "step-0000002.pt"
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 2])
    result = measure_run(broken, tiny_prepared, TimelineSettings(split="test", pairs=2))
    assert [r.step for r in result.rows] == [4]
    assert list(result.errors) == [str(cut)] and "\n" not in result.errors[str(cut)]
