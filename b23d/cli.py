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
    "train": ("b23d.train_cli", "train B2-3Dnet (also under torchrun)"),
    "eval": ("b23d.evaluate", "evaluate a checkpoint with the paper's metrics"),
    "compare": ("b23d.compare", "compare two runs' evaluations step by step, with a significance test"),
    "import": ("b23d.import_cli", "convert a 2D3D-MATR or released B2-3Dnet checkpoint into a B2-3Dnet one"),
    "register": ("b23d.register", "register your own photo and scan (ground truth optional)"),
}


def dispatch(prog: str, description: str, commands: dict[str, tuple[str, str]], argv: list[str]) -> int:
    """Run ``argv[0]`` of ``commands`` ({name: (module, help)}); bad input ends in one error line."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in commands.items():
        sub.add_parser(name, help=help_text, add_help=False)
    if not argv or argv[0] not in commands:
        parser.parse_args(argv or ["--help"])
        return 2
    module = importlib.import_module(commands[argv[0]][0])
    command_parser = argparse.ArgumentParser(prog=f"{prog} {argv[0]}", description=commands[argv[0]][1])
    module.add_arguments(command_parser)
    args = command_parser.parse_args(argv[1:])
    try:
        return int(module.main(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (OSError, ValueError) as error:
        # Bad input ends in one line naming the file or argument, not a traceback.
        print(f"{prog.split()[-1]} {argv[0]}: error: {error}", file=sys.stderr)
        return 1


def main(argv: list[str] | None = None) -> int:
    return dispatch("b23d", __doc__.splitlines()[0], COMMANDS, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
