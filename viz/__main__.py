"""``python -m viz``: the debugger's command line (record, gap, serve).

Like ``b23d``, each sub-command is a module exposing ``add_arguments(parser)`` and ``main(args) -> int``,
imported only when chosen.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "record": ("viz.record", "write per-pair Rerun recordings that step through the pipeline"),
    "gap": ("viz.gap", "modality gap across checkpoints: t-SNE and MMD of image vs point features"),
    "serve": ("viz.serve", "open recordings in the browser viewer, on 127.0.0.1 only"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="python -m viz", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    if not argv or argv[0] not in COMMANDS:
        parser.parse_args(argv or ["--help"])
        return 2
    module = importlib.import_module(COMMANDS[argv[0]][0])
    command_parser = argparse.ArgumentParser(
        prog=f"python -m viz {argv[0]}", description=COMMANDS[argv[0]][1]
    )
    module.add_arguments(command_parser)
    args = command_parser.parse_args(argv[1:])
    try:
        return int(module.main(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (OSError, ValueError) as error:
        # Bad input ends in one line naming the file or argument, not a traceback.
        print(f"viz {argv[0]}: error: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
