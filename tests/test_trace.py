"""Traces round-trip through their .npz file; old, foreign and bad files fail with one clear error and
run no code."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import zipfile
from pathlib import Path

import numpy as np
import pytest

from viz.trace.trace import Trace

pytest_plugins = ["tests.support.viz"]


def _assert_same(a, b, where: str = "trace") -> None:
    """Field-by-field equality: arrays exactly (dtype and shape too), floats NaN-aware."""
    if dataclasses.is_dataclass(a):
        assert type(a) is type(b), where
        for f in dataclasses.fields(a):
            _assert_same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, where
        np.testing.assert_array_equal(a, b, err_msg=where)
    elif isinstance(a, list | tuple):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            _assert_same(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(a, float) and math.isnan(a):
        assert isinstance(b, float) and math.isnan(b), where
    else:
        assert a == b and type(a) is type(b), where


def test_round_trip(viz_trace, tmp_path):
    path = viz_trace.save(tmp_path / "pair.npz")
    loaded = Trace.load(path)
    _assert_same(viz_trace, loaded)
    assert loaded.layout == viz_trace.layout
    assert [p.name for p in tmp_path.iterdir()] == ["pair.npz"]  # no temporary file left behind


def test_round_trip_keeps_missing_parts_missing(viz_trace, tmp_path):
    """None parts (no uncertainty at a scale, no colour picture, failed pose) stay None."""
    trace = copy.deepcopy(viz_trace)
    uhmm = trace.output.uhmm
    uhmm.variance_maps[2] = uhmm.variances[2] = uhmm.means[2] = None
    trace.sample.rgb = None
    trace.output.pose = trace.output.pose_estimate = None
    trace.metrics["rmse"] = math.inf
    trace.metrics["rre"] = math.nan
    loaded = Trace.load(trace.save(tmp_path / "partial.npz"))
    _assert_same(trace, loaded)
    maps = loaded.output.uhmm.variance_maps
    assert maps[2] is None and maps[1] is not None
    assert loaded.metrics["rmse"] == math.inf
    assert not loaded.ransac_inliers.any() and len(loaded.ransac_inliers) == len(loaded.output.fine.pixels)


def test_save_replaces_an_existing_file(viz_trace, tmp_path):
    path = tmp_path / "pair.npz"
    path.write_bytes(b"old")
    viz_trace.save(path)
    assert Trace.load(path).info == viz_trace.info


def test_empty_match_sets_round_trip(viz_trace, tmp_path):
    trace = copy.deepcopy(viz_trace)
    for part in (trace.output.coarse, trace.output.fine):
        for f in dataclasses.fields(part):
            setattr(part, f.name, getattr(part, f.name)[:0])
    trace.output.pose_estimate.inliers = trace.output.pose_estimate.inliers[:0]
    loaded = Trace.load(trace.save(tmp_path / "empty.npz"))
    assert loaded.output.fine.pixels.shape == (0, 2) and loaded.output.coarse.scores.shape == (0,)


def test_load_errors_name_the_file(viz_trace, tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        Trace.load(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_text("not a zip")
    with pytest.raises(ValueError, match="junk.npz: not a readable trace"):
        Trace.load(junk)
    plain = tmp_path / "plain.npz"
    np.savez(plain, x=np.zeros(3))
    with pytest.raises(ValueError, match="plain.npz: not a b23d trace"):
        Trace.load(plain)
    # An array removed from a valid trace.
    path = viz_trace.save(tmp_path / "ok.npz")
    cut = _rewrite(path, tmp_path / "cut.npz", drop="output.uhmm.scores.npy")
    with pytest.raises(ValueError, match="cut.npz: trace is missing 'output.uhmm.scores'"):
        Trace.load(cut)


def _rewrite(source: Path, target: Path, *, drop: str = "", header=None) -> Path:
    """A copy of a trace file without the member ``drop`` and with the header changed by ``header``."""
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w") as new:
        for item in old.infolist():
            if item.filename == drop:
                continue
            data = old.read(item.filename)
            if header is not None and item.filename == "__header__.npy":
                with old.open(item) as handle:
                    text = json.loads(str(np.lib.format.read_array(handle)))
                header(text)
                with new.open("__header__.npy", "w") as handle:
                    np.lib.format.write_array(handle, np.array(json.dumps(text)))
                continue
            new.writestr(item, data)
    return target


def test_old_and_foreign_files_are_refused_in_one_line(viz_trace, tmp_path):
    path = viz_trace.save(tmp_path / "ok.npz")

    def old_version(header):
        header["version"] = 1

    def foreign(header):
        header["format"] = "someone-else"

    def renamed_field(header):
        node = header["nodes"]["output.coarse"]
        node["fields"] = [name if name != "scores" else "similarity" for name in node["fields"]]

    def untrusted_class(header):
        header["nodes"]["output.coarse"]["type"] = "os:PathLike"

    cases = (
        (old_version, "trace format version 1, this version reads 2"),
        (foreign, "not a b23d trace"),
        (renamed_field, "CoarseMatches) does not match this version: lacks scores; has unknown similarity"),
        (untrusted_class, "refused class 'os:PathLike'"),
    )
    for change, says in cases:
        bad = _rewrite(path, tmp_path / f"{change.__name__}.npz", header=change)
        with pytest.raises(ValueError) as error:
            Trace.load(bad)
        message = str(error.value)
        assert message.startswith(str(bad)) and says in message and "\n" not in message, message


def test_the_header_names_the_trace_classes_as_the_format_always_has(viz_trace, tmp_path):
    """``viz.trace:<Class>``, where the module stood when the format was made: files written before and
    after it moved into the viz.trace package are the same, and read the same."""
    path = viz_trace.save(tmp_path / "ok.npz")
    with zipfile.ZipFile(path) as archive, archive.open("__header__.npy") as handle:
        nodes = json.loads(str(np.lib.format.read_array(handle)))["nodes"]
    types = {node["type"] for node in nodes.values() if node["kind"] == "dataclass"}
    own = {t for t in types if not t.startswith("b23d.")}
    assert own == {f"viz.trace:{name}" for name in ("Trace", "TraceInfo", "GroundTruth", "FeatureColors")}
    _assert_same(viz_trace, Trace.load(path))


class _Boom:
    def __reduce__(self):
        return (exec, ("raise SystemExit('pickle ran code')",))


def test_load_never_unpickles(viz_trace, tmp_path):
    """An object array (a pickle) inside the archive is refused, not executed."""
    path = viz_trace.save(tmp_path / "ok.npz")
    evil = tmp_path / "evil.npz"
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(evil, "w") as target:
        for item in source.infolist():
            if item.filename != "output.coarse.scores.npy":
                target.writestr(item, source.read(item.filename))
        with target.open("output.coarse.scores.npy", "w") as handle:
            np.lib.format.write_array(handle, np.array([_Boom()], dtype=object), allow_pickle=True)
    assert b"pickle ran code" in evil.read_bytes()  # the payload is in the file, stored uncompressed
    with pytest.raises(ValueError, match="evil.npz"):
        Trace.load(evil)


# ----------------------------------------------------------------------------- a released checkpoint


@pytest.fixture(scope="module")
def released_trace(tiny_model_overrides, tiny_prepared, tmp_path_factory):
    """The probe's trace of test pair 1 under a small variant-"released" checkpoint, loaded like any."""
    import torch

    from b23d.checkpoint import model_from_checkpoint
    from b23d.data import PairDataset
    from tests.support.viz import save_small_checkpoint
    from viz.trace.probe import Probe

    path = tmp_path_factory.mktemp("released") / "released.pt"
    save_small_checkpoint(path, tiny_model_overrides | {"variant": "released"}, seed=0, step=7)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model, checkpoint = model_from_checkpoint(path)
        assert checkpoint.config.variant == "released"
        config = model.config
        dataset = PairDataset(
            tiny_prepared, "test", image_size=config.image_size, max_points=config.point_backbone.max_points
        )
        with Probe(model) as probe:
            probe.run(dataset[1])
            return probe.trace(checkpoint="released step 7", step=7)
    finally:
        torch.set_num_threads(before)


def test_a_released_checkpoints_trace_has_one_variance_per_level(released_trace, tmp_path):
    from viz.trace.stages import PER_LEVEL_VARIANCE

    trace = Trace.load(released_trace.save(tmp_path / "released.npz"))
    _assert_same(released_trace, trace)
    assert [trace.variance_kind(s) for s in range(3)] == ["per level", "per level", "none"]
    assert trace.output.uhmm.variance_maps[0].shape == (1, 1) and trace.patch_variance(0) is None
    assert trace.level_variance_text(0).startswith(PER_LEVEL_VARIANCE)
    assert trace.level_variance_text(2) == "no uncertainty layer"
    assert len(trace.output.uhmm.interaction_tokens) == 2
    # No per-patch variance to colour the points by: every node neutral, nothing indexed out of range.
    assert np.isnan(trace.node_variance()).all()
    assert trace.point_variance_colors().shape == (len(trace.output.points), 3)


def test_the_viewers_say_one_variance_per_level_instead_of_a_flat_map(released_trace, tmp_path):
    from viz.app.panels import stage_legend, variance_strip
    from viz.app.scene import TraceGeometry
    from viz.app.scores import patch_markdown
    from viz.app.state import patch_matches
    from viz.rerun.record import record_trace
    from viz.trace.stages import PER_LEVEL_VARIANCE, VARIANCE

    geometry = TraceGeometry.from_trace(released_trace)
    assert geometry.variance_textures == [None, None, None]  # no flat map is drawn
    _, ranges = variance_strip(geometry)
    assert all(PER_LEVEL_VARIANCE in r for r in ranges[:2]) and "no uncertainty layer" in ranges[2]
    assert PER_LEVEL_VARIANCE in stage_legend(released_trace, VARIANCE)
    matches = patch_matches(released_trace, released_trace.layout.offsets[1] + 3)  # a level-1 patch
    assert PER_LEVEL_VARIANCE in patch_markdown(released_trace, matches, "released")
    record_trace(released_trace, tmp_path / "released.rrd")


def test_an_older_trace_without_the_new_output_fields_still_loads(viz_trace, tmp_path):
    # Traces saved before UHMMOutput had interaction_tokens / loss_scores: those take their defaults.
    def older(header):
        uhmm = header["nodes"]["output.uhmm"]
        for name in ("interaction_tokens", "loss_scores"):
            uhmm["fields"].remove(name)
            del header["nodes"][f"output.uhmm.{name}"]

    path = _rewrite(viz_trace.save(tmp_path / "new.npz"), tmp_path / "old.npz", header=older)
    loaded = Trace.load(path)
    assert loaded.output.uhmm.interaction_tokens is None and loaded.output.uhmm.loss_scores is None
    np.testing.assert_array_equal(loaded.output.uhmm.scores, viz_trace.output.uhmm.scores)
