"""The app's Atlas tab without a browser: the session is driven through its GUI handles' values.

One app (module scope, no background work) on the tiny prepared dataset and the small demo checkpoints
(``tests.support.app``). The atlas the tab shows is checked against ``python -m viz atlas``'s own
computation (:func:`viz.analysis.atlas.build_atlas`, which loads the checkpoint on its own), not against fixed
numbers.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from tests.support.app import BROKEN, GOOD, OTHER, options
from viz.analysis.atlas import (
    STAGES,
    STEPPER_STAGE,
    AtlasThresholds,
    Stage,
    build_checkpoint_atlas,
    transition,
)
from viz.analysis.atlas_measure import measure_checkpoint
from viz.app.assets import read_manifest
from viz.app.atlas_tab import ALL, CHANGED, CHOOSE, FIXED, REGRESSED, SORTS, TABLE_ROWS, row_label
from viz.app.controls import NO_COMPARISON
from viz.app.server import App
from viz.trace.stages import VIEW_STAGES

pytest_plugins = ["tests.support.viz"]
pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module")
def app(single_thread, demo_assets, tmp_path_factory):
    app = App(read_manifest(demo_assets), options(tmp_path_factory.mktemp("atlas_app")))
    assert app.wait_idle(120)
    yield app
    app.close()


@pytest.fixture(scope="module")
def reference(app):
    """The CLI's atlases of GOOD and OTHER on the app's split, computed apart from the app, under
    thresholds taken from GOOD's measurements so that its pairs fall into several classes (untrained
    models fail every default threshold); the app's atlas is switched to the same thresholds."""
    paths = [app.sources.checkpoints[app.names.index(name)].path for name in (GOOD, OTHER)]
    measured = [measure_checkpoint(p, app.sources.data, app.sources.split, progress=False) for p in paths]
    overlaps = sorted({p.overlap_fraction for p in measured[0].pairs})
    ratios = [p.patch_inlier_ratio for p in measured[0].pairs]
    thresholds = AtlasThresholds(
        min_overlap_fraction=(overlaps[len(overlaps) // 2 - 1] + overlaps[len(overlaps) // 2]) / 2,
        min_patch_inlier_ratio=max(ratios) / 2,
        min_inlier_ratio=0.0,
        min_correct_matches=0,
    )
    atlases = [build_checkpoint_atlas(m, thresholds) for m in measured]
    assert len(set(atlases[0].stages().values())) >= 3, "the reference should cover several classes"
    app.results.atlas.thresholds = thresholds
    return atlases


@pytest.fixture(scope="module")
def view(app, reference):
    view = app.local_session()
    assert app.wait_idle(120)
    return view


def computed(app, view, checkpoint: str, compare: str = NO_COMPARISON):
    """Show ``checkpoint`` (and ``compare``), press the tab's compute button and wait for the atlas."""
    view.controls.checkpoint.value = checkpoint
    view.controls.compare.value = compare
    assert app.wait_idle(120)
    view.panels.atlas.compute.value = True  # a click
    assert app.wait_idle(300)
    return view.panels.atlas


def test_the_tab_waits_for_a_request_without_background_work(app, view):
    tab = view.panels.atlas
    view.controls.checkpoint.value = GOOD
    assert tab.compute.visible and not tab.rows
    assert f"0 / {len(app.results.pairs)} pairs measured" in tab.status.content
    assert not app.results.atlas.requested  # --no-background: nothing runs until asked


def test_bar_chart_and_table_match_the_command_line_atlas(app, view, reference):
    tab = computed(app, view, GOOD)
    expected = reference[0]
    assert not tab.compute.visible and not tab.progress.visible
    assert tab.status.content == f"**{GOOD}**: done"
    (bars,) = tab.counts.figure.data
    assert list(bars.x) == [s.value for s in STAGES]
    assert list(bars.y) == [expected.counts[s] for s in STAGES]
    assert sum(bars.y) == len(app.results.pairs)
    # Every pair's class is the CLI's, and the table lists every pair, in split order by default.
    assert {r.index: r.stage for r in tab.rows} == expected.stages()
    assert [r.index for r in tab.rows] == sorted(expected.stages())
    assert not tab.transition.visible  # one checkpoint: no transition
    shown = min(TABLE_ROWS, len(tab.rows))
    body = [line for line in tab.table.content.splitlines() if line.startswith("| 0")]
    assert len(body) == shown
    assert tab.open.options == (CHOOSE, *(row_label(r) for r in tab.rows))


def test_the_table_fills_row_by_row_and_the_progress_says_what_it_waits_behind(app, view):
    import threading
    import time

    from tests.support.app import NO_POSE
    from viz.app.worker import BACKGROUND

    tab = view.panels.atlas
    view.controls.compare.value = NO_COMPARISON
    view.controls.checkpoint.value = NO_POSE  # no other test measures its atlas
    assert app.wait_idle(120)
    tab.filter.value = ALL
    assert not tab.counts.visible  # nothing measured: no chart with made-up axes
    gate, seen, shown = threading.Event(), [], view.atlas_changed

    def spy() -> None:
        shown()
        seen.append((app.results.atlas.progress(2).done, len(tab.rows), tab.counts.visible))

    view.atlas_changed = spy
    app.worker.submit("demo-set metrics", lambda progress: gate.wait(30), priority=BACKGROUND)
    try:
        while app.worker.status.label != "demo-set metrics":
            time.sleep(0.01)
        view.panels.atlas.compute.value = True  # a click
        assert (
            "0 / " in tab.status.content
            and "waiting behind: demo-set metrics, 1st in the queue" in tab.status.content
        )
    finally:
        gate.set()
    try:
        assert app.wait_idle(300)
    finally:
        del view.atlas_changed
    total = len(app.results.pairs)
    partial = [(done, rows, chart) for done, rows, chart in seen if 0 < done < total]
    assert partial, "no update came between the first and the last pair"
    assert all(rows == done and chart for done, rows, chart in partial)  # one more row per pair measured
    assert seen[-1][:2] == (total, total) and "waiting" not in tab.status.content
    view.controls.checkpoint.value = GOOD
    assert app.wait_idle(120)


def test_sorting_and_filtering_the_pair_table(app, view):
    tab = computed(app, view, GOOD)
    tab.sort.value = "IR, lowest first"
    ratios = [r.inlier_ratio for r in tab.rows]
    assert ratios == sorted(ratios) and len(ratios) == len(app.results.pairs)
    first = tab.table.content.splitlines()[4]  # the first row under the header
    assert first.startswith(f"| {tab.rows[0].index:03d} |")
    tab.sort.value = "RMSE, highest first"
    rmse = [r.rmse for r in tab.rows if r.rmse is not None]
    assert rmse == sorted(rmse, reverse=True)
    assert all(r.rmse is None for r in tab.rows[len(rmse) :])  # no pose: last
    most = max({r.stage for r in tab.rows}, key=lambda s: sum(r.stage == s for r in tab.rows))
    tab.filter.value = most.value
    assert tab.rows and all(r.stage == most for r in tab.rows)
    assert f"{len(tab.rows)} of {len(app.results.pairs)} pairs ({most.value})" in tab.table.content
    tab.filter.value = ALL
    tab.sort.value = next(iter(SORTS))


def test_choosing_a_row_opens_the_pair_at_its_failing_stage(app, view):
    tab = computed(app, view, GOOD)
    tab.sort.value = "class (pipeline order)"
    first, last = tab.rows[0], tab.rows[-1]  # two classes, two stepper stages
    assert STEPPER_STAGE[first.stage] != STEPPER_STAGE[last.stage]
    for row in (first, last):
        tab.open.value = row_label(row)
        assert app.wait_idle(120)
        stage = VIEW_STAGES.index(STEPPER_STAGE[row.stage])
        assert view.state.pair == row.index and view.controls.pair.value == app.results.pairs[row.index].label
        assert view.state.stage == stage and view.controls.stage.value == stage
        assert view.shown[0].geometry.trace.sample.index == row.index  # drawn in this view
        assert tab.open.value == CHOOSE  # ready for the next choice
    tab.sort.value = next(iter(SORTS))


def test_comparing_shows_the_transition_matrix(app, view, reference):
    tab = computed(app, view, GOOD, compare=OTHER)
    expected = transition(*reference)
    assert tab.transition.visible
    (heatmap,) = tab.transition.figure.data
    names = [s.value for s in STAGES]
    np.testing.assert_array_equal(heatmap.z, [[expected.matrix[a][b] for b in names] for a in names])
    assert (
        f"**{len(expected.fixed)} fixed**, **{len(expected.broken)} broken**" in tab.transition_text.content
    )
    assert [b.name for b in tab.counts.figure.data] == [f"A: {GOOD}", f"B: {OTHER}"]
    assert CHANGED in tab.filter.options and FIXED in tab.filter.options
    tab.filter.value = CHANGED
    after = reference[1].stages()
    changed = {i for i, s in reference[0].stages().items() if after[i] != s}
    assert {r.index for r in tab.rows} == changed
    assert len(changed) + expected.unchanged == len(app.results.pairs)
    for line in tab.table.content.splitlines()[4:]:  # each row shows A's class then B's
        if line.startswith("| 0"):
            index, a, b = (cell.strip() for cell in line.split("|")[1:4])
            assert (a, b) == (reference[0].stages()[int(index)], after[int(index)]) and a != b
    view.controls.compare.value = NO_COMPARISON  # the comparison filters go, the filter falls back
    assert tab.filter.value == ALL and CHANGED not in tab.filter.options and not tab.transition.visible


def test_comparing_names_whose_figures_and_calls_failing_earlier_a_regression(app, view, reference):
    tab = computed(app, view, GOOD, compare=OTHER)
    header = next(line for line in tab.table.content.splitlines() if line.startswith("| pair |"))
    assert "| A | B | A: PIR % | A: IR % | A: RMSE m | A: inliers | A: var |" in header
    before, after = (atlas.stages() for atlas in reference)
    failing = [i for i in before if Stage.REGISTERED not in (before[i], after[i]) and before[i] != after[i]]
    regressed = {i for i in failing if STAGES.index(after[i]) < STAGES.index(before[i])}
    assert regressed, "no pair regressed: the test would check nothing"
    text = tab.transition_text.content
    assert (
        f"**{len(regressed)} regressed**" in text and f"{len(failing) - len(regressed)} got further" in text
    )
    assert "moved between failures" not in text
    tab.filter.value = REGRESSED
    assert {r.index for r in tab.rows} == regressed
    tab.filter.value = ALL
    view.controls.compare.value = NO_COMPARISON


def test_the_uncertainty_figures_say_their_n(app, view, reference):
    import re

    tab = computed(app, view, GOOD)
    atlas = app.results.atlas
    measured = list(atlas.runs[atlas.digests[app.names.index(GOOD)]].pairs.values())
    correct = [c for p in measured for c in p.match_correct]
    text = tab.uncertainty.content
    assert f"(n {correct.count(False)} wrong / {correct.count(True)} right)" in text
    rows = [r for r in reference[0].rows if r.normalised_variance is not None]
    for stage in STAGES:
        n = sum(r.stage == stage for r in rows)
        assert re.search(rf"{stage.value} \S+ \(n {n}\)", text), stage
    judged = [r for r in rows if r.stage != Stage.NO_OVERLAP]
    coarse = sum(r.stage == Stage.COARSE for r in judged)
    assert f"(n {coarse} failing / {len(judged) - coarse} not)" in text


def test_the_atlas_is_measured_once_and_read_back_from_the_disk_cache(app, view, demo_assets):
    computed(app, view, GOOD)
    with app.lock:
        app.results.atlas.request(0)  # again: everything is in memory, nothing is queued
        assert not app.worker.status.busy and app.worker.status.queued == 0
    files = list((app.options.cache / "atlas").rglob("*.json"))
    assert len(files) >= 2 * len(app.results.pairs)  # GOOD and OTHER, one file per pair
    reopened = App(read_manifest(demo_assets), dataclasses.replace(app.options, port=0))
    try:
        second = reopened.local_session()
        assert reopened.wait_idle(60)
        reopened.results.atlas.thresholds = app.results.atlas.thresholds
        second.panels.atlas.compute.value = True
        assert reopened.wait_idle(120)
        assert not reopened.jobs._models  # every pair came from the disk cache: no model was loaded
        assert [r.stage for r in second.panels.atlas.rows] == [r.stage for r in view.panels.atlas.rows]
    finally:
        reopened.close()


def test_an_unreadable_checkpoint_says_so_in_the_tab(app, view):
    tab = computed(app, view, BROKEN)
    assert "no pair could be measured" in tab.status.content and "not a readable" in tab.status.content
    assert not tab.rows and not tab.progress.visible
    view.controls.checkpoint.value = GOOD  # the app keeps working
    assert app.wait_idle(60)
    assert view.shown[0].geometry.trace.info.checkpoint == GOOD and tab.rows


def test_a_checkpoint_replaced_on_disk_gets_the_atlas_of_its_new_content(app, reference, tmp_path):
    import shutil

    from viz.app.assets import CheckpointSource, Sources

    good, other = (app.sources.checkpoints[app.names.index(name)].path for name in (GOOD, OTHER))
    path = Path(shutil.copyfile(good, tmp_path / "replaced.safetensors"))
    sources = Sources(app.sources.data, app.sources.split, (CheckpointSource("replaced", path),))
    replaced = App(sources, options(tmp_path))
    try:
        view = replaced.local_session()
        assert replaced.wait_idle(60)
        replaced.results.atlas.thresholds = app.results.atlas.thresholds
        view.panels.atlas.compute.value = True
        assert replaced.wait_idle(120)
        assert {r.index: r.stage for r in view.panels.atlas.rows} == reference[0].stages()
        shutil.copyfile(other, path)  # new bytes under the same name
        assert reference[0].stages() != reference[1].stages()
        with replaced.lock:
            view.request_atlas()  # as switching to the checkpoint (with background work) or the button does
            assert f"0 / {len(replaced.results.pairs)} pairs measured" in view.panels.atlas.status.content
        assert replaced.wait_idle(120)
        assert {r.index: r.stage for r in view.panels.atlas.rows} == reference[1].stages()
    finally:
        replaced.close()


def test_a_pair_that_fails_first_stays_failed_and_the_counts_never_go_down(
    demo_assets, tiny_prepared, tmp_path
):
    """The first pair measured fails (its cloud is gone) before any pair gave the checkpoint a digest:
    it must stay a failure once the others succeed, so that the counts only grow and the atlas is built."""
    import shutil

    from b23d.data import PairDataset
    from viz.app.assets import Sources

    data = tmp_path / "prepared"
    shutil.copytree(tiny_prepared, data)
    entries = PairDataset(data, "test").entries
    (data / "data" / entries[0]["cloud_file"]).unlink()
    failing = sum(e["cloud_file"] == entries[0]["cloud_file"] for e in entries)  # pairs share fragments
    sources = Sources(data=data, split="test", checkpoints=read_manifest(demo_assets).checkpoints[:1])
    broken = App(sources, options(tmp_path))
    try:
        view = broken.local_session()
        assert broken.wait_idle(60)
        seen = []
        shown = view.atlas_changed

        def spy() -> None:
            shown()
            progress = broken.results.atlas.progress(0)
            seen.append((progress.done, progress.failed))

        view.atlas_changed = spy
        view.panels.atlas.compute.value = True
        assert broken.wait_idle(120)
        total = len(broken.results.pairs)
        assert seen[-1] == (total - failing, failing)
        steps = zip(seen, seen[1:], strict=False)
        assert all(a <= b and c <= d for (a, c), (b, d) in steps), f"a count went down: {seen}"
        assert view.panels.atlas.rows and f"{failing} failed" in view.panels.atlas.status.content  # built
    finally:
        broken.close()
