"""The app's caches: keyed by the content the model was loaded from, bounded, and in memory when the folder
cannot be written; the warning on a non-loopback host."""

from __future__ import annotations

import hashlib
import os
import shutil

import numpy as np
import pytest

from tests.support.app import GOOD, OTHER, options
from viz.app.assets import CheckpointSource, Sources, read_manifest
from viz.app.cache import TraceCache
from viz.app.jobs import Jobs
from viz.app.server import App, AppOptions, host_warning
from viz.trace.checkpoints import load_model_snapshot

pytest_plugins = ["tests.support.viz"]
pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture
def live(demo_assets, tmp_path):
    """A checkpoint file that tests replace: a copy of GOOD, and the OTHER file to put in its place."""
    path = tmp_path / "live.safetensors"
    shutil.copyfile(demo_assets / f"{GOOD}.safetensors", path)
    return path, demo_assets / f"{OTHER}.safetensors"


def _replace(path, source) -> None:
    """What ``mv new live.safetensors`` does: a new file (inode) under the old name."""
    staged = path.with_suffix(".new")
    shutil.copyfile(source, staged)
    os.replace(staged, path)


def _jobs(data, checkpoints, cache_folder) -> Jobs:
    sources = Sources(
        data=data, split="test", checkpoints=tuple(CheckpointSource(p.stem, p) for p in checkpoints)
    )
    return Jobs(sources, TraceCache(cache_folder), device="cpu")


def test_a_replaced_checkpoint_never_serves_or_files_the_old_models_results(live, tiny_prepared, tmp_path):
    path, other = live
    jobs = _jobs(tiny_prepared, [path, other], tmp_path / "cache")
    before = jobs.trace(0, 0)
    _replace(path, other)
    # Both a pair never seen and one seen before now come from the new model, in memory and on disk.
    for pair in (1, 0):
        shown = jobs.trace(0, pair)
        expected = jobs.trace(1, pair)  # the same bytes under their own name
        np.testing.assert_array_equal(shown.output.uhmm.scores, expected.output.uhmm.scores)
        key = jobs.cache.key(hashlib.sha256(path.read_bytes()).hexdigest(), tiny_prepared, "test", pair)
        filed = jobs.cache.load(key)
        np.testing.assert_array_equal(filed.output.uhmm.scores, expected.output.uhmm.scores)
    assert not np.array_equal(before.output.uhmm.scores, jobs.trace(0, 0).output.uhmm.scores)


def test_a_file_replaced_while_it_loads_is_filed_under_the_bytes_loaded(live, tiny_prepared, tmp_path):
    """The file changes between the cache lookup (which hashed the old bytes) and the model load."""
    path, other = live
    old_digest = hashlib.sha256(path.read_bytes()).hexdigest()
    jobs = _jobs(tiny_prepared, [path], tmp_path / "cache")
    looked_up = jobs.cache.file_digest

    def replaced_right_after_hashing(where):
        digest = looked_up(where)
        if digest == old_digest:
            _replace(path, other)  # the user's `mv`, just after the app hashed the old file
        return digest

    jobs.cache.file_digest = replaced_right_after_hashing
    trace = jobs.trace(0, 2)
    new_digest = hashlib.sha256(other.read_bytes()).hexdigest()
    _, _, loaded_digest = load_model_snapshot(path)
    assert loaded_digest == new_digest
    old_key = jobs.cache.key(old_digest, tiny_prepared, "test", 2)
    new_key = jobs.cache.key(new_digest, tiny_prepared, "test", 2)
    assert jobs.cache.load(old_key) is None  # nothing filed under the digest of bytes not loaded
    np.testing.assert_array_equal(jobs.cache.load(new_key).output.uhmm.scores, trace.output.uhmm.scores)


def test_snapshot_loading_names_the_file_in_errors(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError) as error:
        load_model_snapshot(bad)
    assert str(bad) in str(error.value) and "b23d-checkpoint-" not in str(error.value)


def test_a_cache_folder_that_cannot_be_written_falls_back_to_memory_once(demo_assets, tmp_path, capsys):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the cache folder should be")
    app = App(read_manifest(demo_assets), options(tmp_path, cache=blocker / "cache"))
    try:
        view = app.local_session()
        assert app.wait_idle(120)
        assert view.shown[0].geometry is not None  # the pair is drawn all the same
        view.controls.pair.value = app.results.pairs[1].label
        assert app.wait_idle(120) and view.shown[0].geometry.trace.sample.index == 1
        assert (
            app.jobs.cache.in_memory
            and app.jobs.cache.load_metrics(app.jobs._key(app.jobs._digest(app.sources.checkpoints[0]), 1))
            is not None
        )
    finally:
        app.close()
    assert len(app.cache_warnings) == 1 and "cannot be written" in app.cache_warnings[0]
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(warnings) == 1 and str(blocker / "cache") in warnings[0]


def test_a_cache_folder_that_fails_later_falls_back_too(viz_trace, tmp_path):
    said = []
    cache = TraceCache(tmp_path / "cache", warn=said.append)
    assert not cache.in_memory
    shutil.rmtree(tmp_path / "cache" / "traces")
    (tmp_path / "cache" / "traces").write_text("the folder became a file")
    cache.save("k", viz_trace)
    cache.save("k2", viz_trace)
    assert cache.in_memory and len(said) == 1
    assert cache.load("k") is viz_trace and cache.load_metrics("k2")[1] == viz_trace.metrics


def test_traces_beyond_the_size_bound_go_least_recently_used_first(viz_trace, tmp_path):
    cache = TraceCache(tmp_path / "cache")
    cache.save("a", viz_trace)
    size = cache.path("a").stat().st_size
    cache.max_bytes = int(2.5 * size)
    cache.save("b", viz_trace)
    os.utime(cache.path("a"), ns=(1, 1))  # a: used longest ago
    os.utime(cache.path("b"), ns=(2, 2))
    assert cache.load("b") is not None  # reading b makes it the most recent
    cache.save("c", viz_trace)
    assert cache.path("c").is_file() and cache.path("b").is_file() and not cache.path("a").exists()
    assert cache.load_metrics("a") is not None  # metrics are tiny and stay


def test_a_non_loopback_host_warns():
    for host in ("127.0.0.1", "::1", "localhost", "127.0.0.2"):
        assert host_warning(host, None) is None
    open_warning = host_warning("0.0.0.0", None)
    assert "anyone" in open_warning and "--token" in open_warning
    assert "only URLs with the token" in host_warning("192.168.1.5", "abc")
    with pytest.raises(ValueError, match="--token"):
        AppOptions(token="has space")


def test_closing_the_app_still_writes_the_traces_it_computed(demo_assets, tmp_path):
    """The cache write runs after the trace is drawn; closing right then must not drop it."""
    app = App(read_manifest(demo_assets), options(tmp_path))
    try:
        assert app.first_ready.wait(120)  # drawn-ready, its write queued behind it
    finally:
        app.close()
    assert len(list((tmp_path / "cache" / "traces").glob("*.npz"))) == 1


def test_a_same_size_copy_with_the_old_mtime_gets_a_new_digest(tmp_path):
    # cp other.safetensors A.safetensors; touch -r (old mtime): size, inode and mtime all stay the same.
    cache = TraceCache(tmp_path / "cache")
    path = tmp_path / "A.safetensors"
    path.write_bytes(b"a" * 64)
    before = cache.file_digest(path)
    stat = path.stat()
    with open(path, "r+b") as handle:  # in place: the same inode
        handle.write(b"b" * 64)
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    after = path.stat()
    assert (after.st_ino, after.st_size, after.st_mtime_ns) == (stat.st_ino, stat.st_size, stat.st_mtime_ns)
    assert cache.file_digest(path) == hashlib.sha256(b"b" * 64).hexdigest() != before


def test_the_app_files_results_by_content_so_a_replaced_checkpoint_shows_no_old_figure(demo_assets, tmp_path):
    """`cp other.safetensors A.safetensors` while the app runs: no tab gets A's old trace, and the demo-set
    row never mixes pairs of the old and the new weights."""
    assets = tmp_path / "assets"
    shutil.copytree(demo_assets, assets)
    app = App(read_manifest(assets), options(tmp_path))
    try:
        view = app.local_session()
        assert app.wait_idle(120) and view.shown[0].geometry is not None
        old_scores = view.shown[0].geometry.trace.output.uhmm.scores
        with app.lock:
            app.results.request_demo(0)
        assert app.wait_idle(240)
        demo = len(app.results.demo_pairs)
        assert app.results.demo_summaries()[0][2] == demo

        _replace(assets / f"{GOOD}.safetensors", assets / f"{OTHER}.safetensors")
        with app.lock:
            assert app.results.geometry(0, 0) is None  # what a new tab asks for: not the old weights'
            assert app.results.demo_summaries()[0][2] == 0  # no old pair counted under the new weights
        view.controls.pair.value = app.results.pairs[1].label
        assert app.wait_idle(120)
        view.controls.pair.value = app.results.pairs[0].label  # back on a pair shown before the copy
        assert app.wait_idle(120)
        expected = app.jobs.trace(1, 0)  # OTHER under its own name: the bytes checkpoint 0 now holds
        shown = view.shown[0].geometry.trace.output.uhmm.scores
        np.testing.assert_array_equal(shown, expected.output.uhmm.scores)
        assert not np.array_equal(shown, old_scores)

        with app.lock:
            app.results.request_demo(0)
        assert app.wait_idle(240)
        name, summary, done, failed, total = app.results.demo_summaries()[0]
        assert (done, failed, total) == (demo, 0, demo)
        from b23d.metrics import PairMetrics, aggregate

        rows = [app.jobs.metrics(1, p)[1:] for p in app.results.demo_pairs]
        expected_mean = aggregate((scene, PairMetrics(**m)) for scene, m in rows).mean.inlier_ratio
        assert summary.mean.inlier_ratio == pytest.approx(expected_mean)
    finally:
        app.close()
