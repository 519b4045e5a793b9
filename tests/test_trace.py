"""Traces round-trip through their .npz file; bad files fail with one clear error and run no code."""

from __future__ import annotations

import copy
import dataclasses
import math
import zipfile

import numpy as np
import pytest

from viz.trace import Trace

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
    elif isinstance(a, list):
        assert len(a) == len(b), where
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
    """None arrays (no uncertainty at a scale, no colour picture, failed pose) stay None."""
    trace = copy.deepcopy(viz_trace)
    trace.uhmm.variance_maps[2] = trace.uhmm.variances[2] = trace.uhmm.means[2] = None
    trace.inputs.rgb = None
    trace.pose.transform = None
    trace.metrics["rmse"] = math.inf
    trace.metrics["rre"] = math.nan
    loaded = Trace.load(trace.save(tmp_path / "partial.npz"))
    _assert_same(trace, loaded)
    assert loaded.uhmm.variance_maps[2] is None and loaded.uhmm.variance_maps[1] is not None
    assert loaded.metrics["rmse"] == math.inf


def test_save_replaces_an_existing_file(viz_trace, tmp_path):
    path = tmp_path / "pair.npz"
    path.write_bytes(b"old")
    viz_trace.save(path)
    assert Trace.load(path).info == viz_trace.info


def test_empty_match_sets_round_trip(viz_trace, tmp_path):
    trace = copy.deepcopy(viz_trace)
    for part in (trace.coarse, trace.fine):
        for f in dataclasses.fields(part):
            setattr(part, f.name, getattr(part, f.name)[:0])
    trace.pose.inliers = trace.pose.inliers[:0]
    loaded = Trace.load(trace.save(tmp_path / "empty.npz"))
    assert loaded.fine.pixels.shape == (0, 2) and loaded.coarse.scores.shape == (0,)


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
    # A field removed from a valid trace.
    path = viz_trace.save(tmp_path / "ok.npz")
    cut = tmp_path / "cut.npz"
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(cut, "w") as target:
        for item in source.infolist():
            if item.filename != "uhmm.scores.npy":
                target.writestr(item, source.read(item.filename))
    with pytest.raises(ValueError, match="cut.npz: trace is missing 'uhmm.scores'"):
        Trace.load(cut)


class _Boom:
    def __reduce__(self):
        return (exec, ("raise SystemExit('pickle ran code')",))


def test_load_never_unpickles(viz_trace, tmp_path):
    """An object array (a pickle) inside the archive is refused, not executed."""
    path = viz_trace.save(tmp_path / "ok.npz")
    evil = tmp_path / "evil.npz"
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(evil, "w") as target:
        for item in source.infolist():
            if item.filename != "coarse.scores.npy":
                target.writestr(item, source.read(item.filename))
        with target.open("coarse.scores.npy", "w") as handle:
            np.lib.format.write_array(handle, np.array([_Boom()], dtype=object), allow_pickle=True)
    assert b"pickle ran code" in evil.read_bytes()  # the payload is in the file, stored uncompressed
    with pytest.raises(ValueError, match="evil.npz"):
        Trace.load(evil)
