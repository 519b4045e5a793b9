"""The ``b23d`` command line: one sub-command per stage of the workflow.

Each sub-command lives in its own module exposing ``add_arguments(parser)`` and ``main(args) -> int``;
they are imported only when chosen, so ``b23d synth`` never pays for the model's imports.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("b23d.data.synth.cli", "generate procedural indoor scenes in a real raw layout"),
    "prepare": ("b23d.data.prepare", "turn raw RGB-D sequences into registration pairs"),
    "train": ("b23d.train", "train B2-3Dnet (also under torchrun)"),
    "eval": ("b23d.evaluate", "evaluate a checkpoint with the paper's metrics"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="b23d", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    if not argv or argv[0] not in COMMANDS:
        parser.parse_args(argv or ["--help"])
        return 2
    module = importlib.import_module(COMMANDS[argv[0]][0])
    command_parser = argparse.ArgumentParser(prog=f"b23d {argv[0]}", description=COMMANDS[argv[0]][1])
    module.add_arguments(command_parser)
    args = command_parser.parse_args(argv[1:])
    try:
        return int(module.main(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (OSError, ValueError) as error:
        # Bad input ends in one line naming the file or argument, not a traceback.
        print(f"b23d {argv[0]}: error: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
