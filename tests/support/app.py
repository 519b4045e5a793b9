"""Demo-like assets and app options for the app's tests, benchmarks and screenshot scripts.

``write_demo_assets`` writes a manifest like ``assets/manifest.json`` with small compact checkpoints: two
that run (:data:`GOOD`, :data:`OTHER`), one whose pose step can never succeed (:data:`NO_POSE`), one that
is not a checkpoint (:data:`BROKEN`) and one that does not exist (:data:`MISSING`); the ``demo_assets``
fixture of :mod:`tests.support.viz` writes them once per session.
"""

from __future__ import annotations

import json
from pathlib import Path

GOOD, OTHER, NO_POSE, BROKEN, MISSING = "untrained", "other-seed", "no-pose", "broken", "missing"
# Fine matches at any similarity, so random weights still give fine matches, RANSAC and a pose.
APP_OVERRIDES = {"matching__fine_min_similarity": -1.0}


def write_demo_assets(folder: Path, data: Path, overrides: dict) -> Path:
    """A manifest like assets/manifest.json with compact checkpoints; returns the folder."""
    from b23d.checkpoint_format import export_compact
    from tests.support.viz import small_model

    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for name, seed, extra in (
        (GOOD, 0, {}),
        (OTHER, 1, {}),
        (NO_POSE, 0, {"pose__min_correspondences": 10**6}),
    ):
        model = small_model(overrides | APP_OVERRIDES | extra, seed)
        export_compact(
            folder / f"{name}.safetensors", config=model.config, model_state=model.state_dict(), step=seed
        )
        entries.append({"name": name, "path": f"{name}.safetensors", "ablation": "full", "step": seed})
    (folder / f"{BROKEN}.safetensors").write_bytes(b"this is not a checkpoint")
    entries.append({"name": BROKEN, "path": f"{BROKEN}.safetensors"})
    entries.append({"name": MISSING, "path": "nowhere/missing.safetensors"})
    # The tests open on GOOD, which is not the most trained (OTHER has step 1): the manifest says so.
    manifest = {"data": str(data), "split": "test", "default": GOOD, "checkpoints": entries}
    (folder / "manifest.json").write_text(json.dumps(manifest), encoding="utf-8")
    return folder


def options(tmp: Path, **changes):
    """:class:`viz.app.server.AppOptions` for a test: any free port, caches under ``tmp``, no background."""
    from viz.app.server import AppOptions

    fields = dict(port=0, cache=tmp / "cache", recordings=tmp / "recordings", background=False)
    fields.update(gap_pairs=1, gap_points=40)
    return AppOptions(**(fields | changes))


__all__ = ["APP_OVERRIDES", "BROKEN", "GOOD", "MISSING", "NO_POSE", "OTHER", "options", "write_demo_assets"]
