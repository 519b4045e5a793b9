"""What the app opens: the demo manifest in ``assets/`` or the data and checkpoints named on the command line.

``assets/manifest.json`` (``default``, optional: the checkpoint a new tab opens on; without it, the most
trained full model)::

    {"data": "demo/prepared", "split": "test", "default": "trained",
     "checkpoints": [{"name": "trained", "path": "trained.safetensors", "ablation": "full",
                      "step": 20000, "command": "b23d train ..."}, ...]}

Paths are relative to the manifest's folder (absolute ones are kept). ``--data`` / ``--checkpoints`` /
``--split`` replace the manifest's entries; with both ``--data`` and ``--checkpoints`` no manifest is
needed. ``--image`` / ``--cloud`` / ``--intrinsics`` or ``--pairs`` (:mod:`viz.trace.user_inputs`) open your
own pairs instead of prepared data; they need no manifest when ``--checkpoints`` is given. A checkpoint that
is missing or unreadable is still listed: the app shows its error when it is picked, so one bad file never
stops the others from opening.
"""

from __future__ import annotations

import dataclasses
import glob
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from viz.trace.user_inputs import UserPairFiles

MANIFEST = "manifest.json"
DEFAULT_ASSETS = Path(__file__).resolve().parents[2] / "assets"
COMMAND_CHARS = 44  # of the "made by" command beside the checkpoint choice (one line of the controls)
BUILD_HINT = "pass --data DIR --checkpoints CK... to open your own (docs/APP.md says how to build the demo)"


@dataclass(frozen=True)
class CheckpointSource:
    """One checkpoint the app can show."""

    name: str  # shown in the selector ("trained", "run-a/step-0004000")
    path: Path
    ablation: str = ""  # BL, M1, M2, M3 or full (the paper's Figure 4a), "" unknown
    step: int | None = None  # training step, None unknown
    command: str = ""  # how it was made

    @property
    def markdown(self) -> str:
        """What the checkpoint choice says of it: path, ablation, step, how it was made (cut to one line:
        a full training command took 8 lines of the controls; :attr:`command_markdown` holds it)."""
        parts = [f"`{self.path}`"]
        if self.ablation:
            parts.append(f"ablation {self.ablation}")
        if self.step is not None:
            parts.append(f"step {self.step}")
        command = self.command
        if len(command) > COMMAND_CHARS:
            command = command[: COMMAND_CHARS - 1].rstrip() + "…"
        return ", ".join(parts) + (f"  \nmade by `{command}`" if command else "")

    @property
    def command_markdown(self) -> str:
        """The whole command, for where it is shown on demand ("" when none is known)."""
        return f"`{self.command}`" if self.command else ""


@dataclass(frozen=True)
class Sources:
    """The pairs and the checkpoints to show: a prepared split, or a user's own pairs."""

    data: Path | None  # prepared root (metadata/, data/); None with user pairs
    split: str
    checkpoints: tuple[CheckpointSource, ...]
    manifest: Path | None = None  # where they came from, None: the command line
    user_pairs: tuple[UserPairFiles, ...] = ()  # a user's own pairs, shown instead of ``data``
    default: str | None = None  # the manifest's "default": the checkpoint a new tab opens on
    runs: tuple[Path, ...] = ()  # training run folders the app follows (``--run``): new checkpoints appear

    @property
    def default_checkpoint(self) -> int:
        """Index of the checkpoint a new tab opens on: the one the manifest names as ``default``, else the
        most trained of the full model (highest step; of any ablation when no full one has a step), the
        first one on a tie or when no step is known."""
        names = [c.name for c in self.checkpoints]
        if self.default in names:
            return names.index(self.default)
        stepped = [(c.step, -i) for i, c in enumerate(self.checkpoints) if c.step is not None]
        full = [
            (c.step, -i)
            for i, c in enumerate(self.checkpoints)
            if c.step is not None and c.ablation == "full"
        ]
        best = max(full or stepped, default=None)
        return 0 if best is None else -best[1]

    @property
    def describe(self) -> str:
        """Where the pairs come from, for messages: "prepared/7scenes (test)" or "your own pairs"."""
        return "your own pairs" if self.user_pairs else f"{self.data} ({self.split})"


def read_manifest(assets: str | Path) -> Sources:
    """The sources ``<assets>/manifest.json`` names; FileNotFoundError / ValueError naming the file."""
    path = Path(assets) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: {BUILD_HINT}")
    try:
        payload = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from None
    if not isinstance(payload, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(payload).__name__}")
    missing = [key for key in ("data", "checkpoints") if key not in payload]
    if missing:
        raise ValueError(f"{path}: missing {', '.join(repr(key) for key in missing)}")
    entries = payload["checkpoints"]
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{path}: 'checkpoints' must be a non-empty list")
    folder = path.parent
    checkpoints = _unique_names(tuple(_entry(folder, entry, path, i) for i, entry in enumerate(entries)))
    default = payload.get("default")
    if default is not None and default not in [c.name for c in checkpoints]:
        raise ValueError(f"{path}: 'default' {default!r} is not one of the checkpoints' names")
    return Sources(
        data=_resolve(folder, payload["data"], path, "data"),
        split=str(payload.get("split", "test")),
        checkpoints=checkpoints,
        manifest=path,
        default=default,
    )


def expand_checkpoints(patterns: list[str]) -> list[Path]:
    """Paths for ``--checkpoints`` arguments: globs expanded (sorted), plain paths kept even when missing.

    A glob that matches nothing is an error (ValueError naming it); a missing plain path is not: the
    app lists it and shows why it cannot be read.
    """
    paths: list[Path] = []
    for pattern in patterns:
        if glob.has_magic(pattern):
            matches = sorted(glob.glob(pattern, recursive=True))
            if not matches:
                raise ValueError(f"--checkpoints {pattern}: no file matches")
            paths.extend(Path(match) for match in matches)
        else:
            paths.append(Path(pattern))
    return list(dict.fromkeys(paths))


def checkpoint_name(path: Path) -> str:
    """ "<run>/<stem>" for ``<run>/checkpoints/<stem>.pt`` (the trainer's layout), else the file's stem."""
    if path.parent.name == "checkpoints" and path.parent.parent.name:
        return f"{path.parent.parent.name}/{path.stem}"
    return path.stem


def run_checkpoint_sources(run: Path) -> list[CheckpointSource]:
    """The checkpoints of a ``b23d train --out`` folder, by step, named "<run>/step-<n>" with their step
    and the run's ablation (from its config.json, when readable)."""
    from b23d.run_folder import checkpoint_files

    ablation = _run_config(run).get("model", {}).get("ablation", "")
    return [
        CheckpointSource(checkpoint_name(path), path, ablation=str(ablation), step=step)
        for step, path in checkpoint_files(run)
    ]


def _run_config(run: Path) -> dict:
    try:
        config = json.loads((run / "config.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return config if isinstance(config, dict) else {}


def _run_sources(runs: tuple[Path, ...]) -> tuple[tuple[CheckpointSource, ...], Path | None]:
    """Every ``--run`` folder's checkpoints, and the data set the first run trained on (config.json)."""
    entries: list[CheckpointSource] = []
    data = None
    for run in runs:
        if not run.is_dir():
            raise ValueError(f"--run {run}: not a folder")
        entries.extend(run_checkpoint_sources(run))
        trained_on = _run_config(run).get("train", {}).get("data")
        if data is None and isinstance(trained_on, str) and Path(trained_on).is_dir():
            data = Path(trained_on)
    return tuple(entries), data


def resolve_sources(
    assets: str | Path = DEFAULT_ASSETS,
    *,
    data: str | Path | None = None,
    checkpoints: list[str] | None = None,
    split: str | None = None,
    user_pairs: tuple[UserPairFiles, ...] | list[UserPairFiles] = (),
    runs: tuple[Path, ...] | list[Path] = (),
) -> Sources:
    """The manifest in ``assets`` with the command line's ``--data`` / ``--checkpoints`` / ``--split`` on top,
    or ``user_pairs`` (then the manifest gives only the checkpoints, when ``checkpoints`` does not).

    Without a manifest, ``data`` (or ``user_pairs``) and ``checkpoints`` are required (FileNotFoundError
    saying so). ``runs`` (``--run``) lists the run folders' checkpoints (after ``checkpoints``) and the app
    follows them; without ``data`` their pairs are the split of the data set the first run trained on.
    """
    runs = tuple(Path(r) for r in runs)
    if runs:
        if user_pairs:
            raise ValueError("--run and --image / --pairs: a run's timeline needs its prepared data (--data)")
        entries, trained_on = _run_sources(runs)
        if checkpoints:
            listed = tuple(CheckpointSource(checkpoint_name(p), p) for p in expand_checkpoints(checkpoints))
            entries = listed + entries
        if not entries:
            raise ValueError(f"--run {runs[0]}: no step-<n>.pt checkpoints yet in {runs[0] / 'checkpoints'}")
        data = data if data is not None else trained_on
        manifest = read_manifest(assets) if data is None else None
        return Sources(
            data=Path(data) if data is not None else manifest.data,
            split=split or "val",
            checkpoints=_unique_names(entries),
            runs=runs,
        )
    if user_pairs:
        if data is not None or split is not None:
            raise ValueError("--data / --split and --image / --pairs: give prepared data or your own pairs")
        if checkpoints:
            entries = tuple(CheckpointSource(checkpoint_name(p), p) for p in expand_checkpoints(checkpoints))
        else:
            entries = read_manifest(assets).checkpoints
        return Sources(data=None, split="", checkpoints=_unique_names(entries), user_pairs=tuple(user_pairs))
    manifest = None
    if data is None or not checkpoints:
        manifest = read_manifest(assets)
    if checkpoints:
        entries = tuple(CheckpointSource(checkpoint_name(p), p) for p in expand_checkpoints(checkpoints))
    else:
        entries = manifest.checkpoints
    return Sources(
        data=Path(data) if data is not None else manifest.data,
        split=split or (manifest.split if manifest is not None else "test"),
        checkpoints=_unique_names(entries),
        manifest=None if manifest is None else manifest.manifest,
        default=None if checkpoints or manifest is None else manifest.default,
    )


def _unique_names(entries: tuple[CheckpointSource, ...]) -> tuple[CheckpointSource, ...]:
    """The selector needs distinct labels: a repeated name gets " (2)", " (3)", ..."""
    seen: dict[str, int] = {}
    unique = []
    for entry in entries:
        seen[entry.name] = seen.get(entry.name, 0) + 1
        count = seen[entry.name]
        unique.append(entry if count == 1 else dataclasses.replace(entry, name=f"{entry.name} ({count})"))
    return tuple(unique)


def _resolve(folder: Path, value: Any, path: Path, field: str) -> Path:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{path}: {field!r} must be a non-empty path string")
    resolved = Path(value)
    return resolved if resolved.is_absolute() else folder / resolved


def _entry(folder: Path, entry: Any, path: Path, index: int) -> CheckpointSource:
    where = f"checkpoints[{index}]"
    if not isinstance(entry, dict) or "path" not in entry:
        raise ValueError(f"{path}: {where} must be an object with a 'path'")
    step = entry.get("step")
    if step is not None and not isinstance(step, int):
        raise ValueError(f"{path}: {where}.step must be an integer, got {step!r}")
    checkpoint = _resolve(folder, entry["path"], path, f"{where}.path")
    return CheckpointSource(
        name=str(entry.get("name") or checkpoint.stem),
        path=checkpoint,
        ablation=str(entry.get("ablation", "")),
        step=step,
        command=str(entry.get("command", "")),
    )


__all__ = [
    "BUILD_HINT",
    "DEFAULT_ASSETS",
    "CheckpointSource",
    "Sources",
    "checkpoint_name",
    "expand_checkpoints",
    "read_manifest",
    "resolve_sources",
    "run_checkpoint_sources",
]
