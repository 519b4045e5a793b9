"""``python -m viz``: the debugger's command line (record, gap, atlas, serve, timeline).

Like ``b23d``, each sub-command is a module of :mod:`viz.cli` exposing ``add_arguments(parser)`` and
``main(args) -> int``, imported only when chosen. A new command gets its module in :mod:`viz.cli` and its
line here.
"""

from __future__ import annotations

import sys

from b23d.cli import dispatch

COMMANDS: dict[str, tuple[str, str]] = {
    "record": ("viz.cli.record", "write per-pair Rerun recordings that step through the pipeline"),
    "gap": ("viz.cli.gap", "modality gap across checkpoints: t-SNE and MMD of image vs point features"),
    "atlas": (
        "viz.cli.atlas",
        "failure atlas: where each pair first fails, what a second checkpoint changed",
    ),
    "serve": ("viz.cli.serve", "open recordings in the browser viewer, on 127.0.0.1 only"),
    "timeline": (
        "viz.cli.timeline",
        "a training run's checkpoints measured on the same pairs: curves over steps",
    ),
}


def main(argv: list[str] | None = None) -> int:
    return dispatch(
        "python -m viz", __doc__.splitlines()[0], COMMANDS, sys.argv[1:] if argv is None else argv
    )


if __name__ == "__main__":
    raise SystemExit(main())
