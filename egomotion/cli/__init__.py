"""``egomotion`` command line: one entry point, one module per group of subcommands.

Each module in ``COMMAND_MODULES`` has ``register(parsers: CommandParsers)`` that adds its
subcommands and sets ``func`` (``args -> exit code``). Modules keep heavy imports (torch,
zenoh, fastapi) inside their functions so ``egomotion --help`` stays fast.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from dataclasses import dataclass
from pathlib import Path

COMMAND_MODULES = [
    "egomotion.cli.run",  # run, demo
    "egomotion.cli.evaluate",  # eval odometry | flow | depth | inliers
    "egomotion.cli.report",  # report
    "egomotion.cli.train",  # train, model-info, export-onnx
    "egomotion.cli.streaming",  # router, worker, stream
    "egomotion.cli.serving",  # serve, submit
    "egomotion.cli.secure",  # secure-zenoh
]


@dataclass
class CommandParsers:
    """Where command modules add their subcommands."""

    root: argparse._SubParsersAction
    eval: argparse._SubParsersAction


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit code 2, no traceback."""


def output_folder(value: str) -> str:
    """argparse ``type`` for ``--out``: refuse, before any work is done, a path that is (or lies under) a file."""
    path = Path(value)
    for existing in (path, *path.parents):
        if existing.exists():
            if not existing.is_dir():
                what = "is a file" if existing == path else f"lies under {existing}, which is a file"
                raise argparse.ArgumentTypeError(f"{value} {what}, not a folder")
            break
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="egomotion",
        description="Stereo egomotion by motion-field RANSAC: offline runs, evaluation, training, streaming, batch service.",
    )
    parser.add_argument("--log-level", default=None, help="DEBUG, INFO, WARNING (default), ERROR")
    root = parser.add_subparsers(dest="command", metavar="COMMAND")
    root.required = True
    eval_parser = root.add_parser("eval", help="evaluate estimates against ground truth (prints JSON)")
    eval_sub = eval_parser.add_subparsers(dest="eval_command", metavar="WHAT")
    eval_sub.required = True
    parsers = CommandParsers(root=root, eval=eval_sub)
    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name) is None:  # a command group not built yet
            continue
        importlib.import_module(name).register(parsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.log_level:
        import logging

        logging.basicConfig(level=args.log_level.upper())
    return run_command(f"egomotion {args.command}", lambda: args.func(args))


def run_command(name: str, command) -> int:
    """Run ``command()`` as a program would: its exit code, or a one-line error (exit 2) for the user's
    mistakes and missing files, 130 on Ctrl-C; a traceback only for a defect."""
    try:
        return int(command() or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (UserError, ValueError, FileNotFoundError, OSError) as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
