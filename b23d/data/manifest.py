"""The manifest that ties a prepared root's metadata to the data it was written with.

``b23d prepare`` writes a whole data set at once (see :mod:`b23d.data.prepare`): every run gets a
random *generation* id, stored in two places,

- ``<root>/metadata/manifest.json``: the generation, the dataset and the prepare settings, and the
  SHA-256 of every pair list the run wrote;
- ``<root>/data/generation.json``: the same generation id (and settings, for people reading it),

so a reader can tell metadata from one run paired with files from another, or a pair list edited after
the fact. :func:`check_manifest` is what :class:`~b23d.data.PairDataset` runs. A root without
``metadata/manifest.json`` (one prepared for 2D3D-MATR, or a hand-made list) is read as it is;
removing the manifest is how to use a hand-edited pair list.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

MANIFEST_FILE = "manifest.json"  # in metadata/
GENERATION_FILE = "generation.json"  # in data/
STAGING_PREFIX = ".prepare-"  # <root>/.prepare-<generation>/: a run in progress (or one killed)
COMMITTED_FILE = "COMMITTED"  # in the staging folder: complete, being moved into place
FORMAT_VERSION = 1


class MetadataError(ValueError):
    """Metadata that cannot be used: malformed entries, or files that do not belong together."""


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def interrupted_commit(root: Path) -> Path | None:
    """A staging folder of a run that finished writing but was stopped while moving it into place."""
    for staging in sorted(Path(root).glob(f"{STAGING_PREFIX}*")):
        if (staging / COMMITTED_FILE).is_file():
            return staging
    return None


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as error:
        raise MetadataError(f"{path}: not a readable manifest ({type(error).__name__})") from None
    if not isinstance(data, dict) or not isinstance(data.get("generation"), str):
        raise MetadataError(f"{path}: not a b23d prepare manifest (no generation id)")
    return data


def read_generation(path: Path) -> str:
    """The generation id of a manifest or generation file b23d prepare wrote (MetadataError if not one)."""
    if not Path(path).is_file():
        raise MetadataError(f"{path}: no b23d prepare manifest")
    return _read_json(Path(path))["generation"]


def refuse_interrupted_commit(root: Path) -> None:
    """Raise :class:`MetadataError` while a stopped prepare run is half moved into ``root``."""
    staging = interrupted_commit(root)
    if staging is not None:
        raise MetadataError(
            f"{root}: a b23d prepare run was stopped while putting its result in place ({staging.name}); "
            f"rerun b23d prepare --out {root} to complete it"
        )


def check_manifest(root: Path, metadata_file: Path) -> None:
    """Raise :class:`MetadataError` unless ``metadata_file`` belongs with ``<root>/data``."""
    root = Path(root)
    refuse_interrupted_commit(root)
    manifest_path = root / "metadata" / MANIFEST_FILE
    if not manifest_path.is_file():
        return  # not written by b23d prepare (a 2D3D-MATR root, a hand-made list)
    manifest = _read_json(manifest_path)
    generation_path = root / "data" / GENERATION_FILE
    if not generation_path.is_file():
        raise MetadataError(
            f"{manifest_path}: data/{GENERATION_FILE} is missing: these pair lists and {root / 'data'} "
            "were not written by the same b23d prepare run"
        )
    data_generation = _read_json(generation_path)["generation"]
    if data_generation != manifest["generation"]:
        raise MetadataError(
            f"{manifest_path}: generation {manifest['generation']} but {generation_path} is "
            f"{data_generation}: the pair lists and the data come from different b23d prepare runs"
        )
    digests = manifest.get("splits", {})
    expected = digests.get(metadata_file.name) if isinstance(digests, dict) else None
    if expected is not None and sha256_file(metadata_file) != expected:
        raise MetadataError(
            f"{metadata_file}: changed since b23d prepare wrote it (its SHA-256 is not the manifest's); "
            f"remove {manifest_path} to use an edited pair list"
        )


def write_manifests(metadata_dir: Path, data_dir: Path, generation: str, description: dict[str, Any]) -> None:
    """Write both manifests of a finished run (the pair lists must be written already)."""
    splits = {path.name: sha256_file(path) for path in sorted(metadata_dir.glob("*.pkl")) if path.is_file()}
    common = {"format": FORMAT_VERSION, "generation": generation, **description}
    (metadata_dir / MANIFEST_FILE).write_text(json.dumps({**common, "splits": splits}, indent=2) + "\n")
    (data_dir / GENERATION_FILE).write_text(json.dumps(common, indent=2) + "\n")


__all__ = [
    "COMMITTED_FILE",
    "GENERATION_FILE",
    "MANIFEST_FILE",
    "STAGING_PREFIX",
    "MetadataError",
    "check_manifest",
    "interrupted_commit",
    "refuse_interrupted_commit",
    "write_manifests",
]
