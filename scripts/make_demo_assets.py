"""Build ``assets/``: a few test pairs of the generated benchmark and compact checkpoints, with a manifest.

    .venv/bin/python scripts/make_demo_assets.py --bench runs/synth-bench --pairs 8 --in-training-step 1000

A later sitting that continued the runs elsewhere (``--init-from`` the committed assets, on a machine
without the first runs) re-exports only what it trained and keeps the rest, each command chain extended:

    .venv/bin/python scripts/make_demo_assets.py --bench runs/synth-bench --full-run RUN --bl-run RUN \
        --keep untrained in-training --then-full "b23d train ..." --then-bl "b23d train ..."

Reads the prepared benchmark (``scripts/make_synth_benchmark.sh``) and the ``full`` and ``BL`` training
runs inside it; writes ``assets/demo/`` (the chosen test pairs in the prepared layout, self-contained)
and float16 safetensors of the ``full`` model untrained (its seed-0 initialisation), in training and
trained, and of ``BL`` trained, plus ``assets/manifest.json`` saying which command made each file.
``--fine-min-similarity T`` would store another fine threshold in the exported configs (the manifest then
says so); the current assets keep their own (the reference's 0.75 on ``0.5 (1 + cos)``), at which the
trained checkpoints keep fine matches.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import torch

from b23d.checkpoint import load_checkpoint
from b23d.checkpoint_format import export_compact
from b23d.config import replace_fields, to_dict
from b23d.data.safe_pickle import safe_dump_pickle, safe_load_pickle
from b23d.fileio import atomic_write_text
from b23d.model.b23dnet import B23DNet
from b23d.run_folder import latest_checkpoint

_TRAIN = (
    "b23d train --preset synth-small --data {data} --out {run} --ablation {ablation} --seed 0 "
    "--checkpoint-every 500 --precision fp32 --threads 1 --workers 1"
)
# How each run was made (docs/RESULTS.md): full and BL side by side with the same budget, one thread
# each, in two sittings (the second resumed the first's last checkpoint with the same settings).
TRAIN_COMMANDS = {
    ablation: _TRAIN + " --time-limit 75; then the same with --resume --time-limit 85"
    for ablation in ("full", "BL")
}


def _pick_pairs(entries: list[dict], count: int) -> list[int]:
    """About ``count`` pairs spread evenly over the test scenes and over each scene's sequence."""
    by_scene: dict[str, list[int]] = {}
    for index, entry in enumerate(entries):
        by_scene.setdefault(entry["scene_name"], []).append(index)
    per_scene = -(-count // len(by_scene))  # ceil
    chosen = []
    for indices in by_scene.values():
        picks = np.linspace(0, len(indices) - 1, min(per_scene, len(indices))).round().astype(int)
        chosen += [indices[i] for i in sorted(set(picks.tolist()))]
    return sorted(chosen[:count])


def copy_pairs(prepared: Path, out: Path, count: int) -> tuple[Path, int]:
    metadata = prepared / "metadata" / "test-full.pkl"
    entries = safe_load_pickle(metadata)
    chosen = [entries[i] for i in _pick_pairs(entries, count)]
    for entry in chosen:
        for key in ("image_file", "depth_file", "cloud_file"):
            target = out / "data" / entry[key]
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(prepared / "data" / entry[key], target)
        intrinsics = Path(entry["scene_name"]) / "camera-intrinsics.txt"
        shutil.copyfile(prepared / "data" / intrinsics, out / "data" / intrinsics)
    safe_dump_pickle(chosen, out / "metadata" / "test-full.pkl")
    return out, len(chosen)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", type=Path, default=Path("runs/synth-bench"))
    parser.add_argument("--assets", type=Path, default=Path("assets"))
    parser.add_argument("--pairs", type=int, default=8)
    parser.add_argument("--in-training-step", type=int, default=1000)
    parser.add_argument("--full-run", type=Path, help="the full run (default: BENCH/full)")
    parser.add_argument("--bl-run", type=Path, help="the BL run (default: BENCH/BL)")
    parser.add_argument(
        "--keep", nargs="+", default=[], choices=["untrained", "in-training"],
        help="keep these assets and their manifest entries as they are (their runs are not here)",
    )  # fmt: skip
    parser.add_argument("--then-full", help="what the full run's sitting did, appended to its command chain")
    parser.add_argument("--then-bl", help="what the BL run's sitting did, appended to its command chain")
    parser.add_argument(
        "--fine-min-similarity",
        type=float,
        help="store this fine-matching threshold in the exported configs (the manifest says so); default: "
        "the trained config's",
    )
    args = parser.parse_args(argv)
    prepared = args.bench / "prepared"
    demo = args.assets / "demo"
    previous = _previous_entries(args.assets / "manifest.json")
    missing = [name for name in args.keep if name not in previous]
    if missing:
        sys.exit(f"--keep {' '.join(missing)}: not in {args.assets / 'manifest.json'}")
    if demo.exists():
        shutil.rmtree(demo)
    _, pairs = copy_pairs(prepared, demo, args.pairs)

    checkpoints = []
    full_run = args.full_run or args.bench / "full"
    bl_run = args.bl_run or args.bench / "BL"
    then = {"full": args.then_full, "BL": args.then_bl}
    trained = load_checkpoint(latest_checkpoint(full_run))
    # Untrained: the seed-0 initialisation the full run started from (Trainer seeds torch with --seed).
    torch.manual_seed(0)
    untrained_state = B23DNet(trained.config).state_dict()
    # (name, its (state, config, step) when exported, ablation, the command note): loaded only when exported
    sources = [
        (
            "untrained",
            lambda: (untrained_state, trained.config, 0),
            "full",
            "the seed-0 initialisation of " + str(full_run),
        ),
        (
            "in-training",
            lambda: _state(full_run / "checkpoints" / f"step-{args.in_training_step:07d}.pt"),
            "full",
            None,
        ),
        ("trained", lambda: (trained.model_state, trained.config, trained.step), "full", None),
        ("BL", lambda: _state(latest_checkpoint(bl_run)), "BL", None),
    ]
    for name, load, ablation, note in sources:
        if name in args.keep:
            checkpoints.append(previous[name])
            continue
        state, config, step = load()
        path = args.assets / f"{name}.safetensors"
        run = full_run if ablation == "full" else bl_run
        command = note or TRAIN_COMMANDS[ablation].format(data=prepared, run=run, ablation=ablation)
        if then[ablation] and name in ("trained", "BL"):
            command = f"{previous[name]['command'] if name in previous else command}; then {then[ablation]}"
        if args.fine_min_similarity is not None:
            config = replace_fields(config, {"matching.fine_min_similarity": args.fine_min_similarity})
            command += (
                f"; exported with matching.fine_min_similarity={args.fine_min_similarity:g} (docs/RESULTS.md)"
            )
        export_compact(path, config=config, model_state=state, step=step)
        checkpoints.append({
            "name": name, "path": path.name, "ablation": ablation, "step": step,
            "command": command, "size_mb": round(path.stat().st_size / 2**20, 2),
        })  # fmt: skip
    data_command = (
        f"bash scripts/make_synth_benchmark.sh {args.bench} && "
        f"python scripts/make_demo_assets.py --bench {args.bench} --pairs {args.pairs} "
        f"--in-training-step {args.in_training_step}"
    )
    if args.fine_min_similarity is not None:
        data_command += f" --fine-min-similarity {args.fine_min_similarity:g}"
    manifest = {
        "data": "demo",
        "split": "test",
        "pairs": pairs,
        "data_command": data_command,
        "model": to_dict(trained.config)["name"],
        "default": "trained",  # the app opens on it
        "checkpoints": checkpoints,
    }
    atomic_write_text(args.assets / "manifest.json", json.dumps(manifest, indent=2) + "\n")
    total = sum(p.stat().st_size for p in args.assets.rglob("*") if p.is_file()) / 2**20
    print(f"wrote {args.assets}: {pairs} pairs, {len(checkpoints)} checkpoints, {total:.1f} MB in all")
    return 0


def _previous_entries(manifest: Path) -> dict[str, dict]:
    """The current manifest's checkpoint entries by name ({} without a manifest)."""
    if not manifest.is_file():
        return {}
    return {entry["name"]: entry for entry in json.loads(manifest.read_text())["checkpoints"]}


def _state(path: Path) -> tuple[dict, object, int]:
    checkpoint = load_checkpoint(path)
    return checkpoint.model_state, checkpoint.config, checkpoint.step


if __name__ == "__main__":
    sys.exit(main())
