"""``python -m egomotion.cli.peer``: the OpenCV peer over a sequence as ``egomotion run`` runs ours (same options,
outputs and summary), so the two can be timed as whole processes (``benchmarks.speed``)."""
from __future__ import annotations

import argparse

from ..baselines.opencv_vo import OpenCVStereoVO, OpenCVVOConfig
from ..estimator_options import parse_size
from . import run_command
from .run import add_sequence_options, cmd_run


def main(argv: list[str] | None = None) -> int:
    """Parse the peer's options and run it over the sequence."""
    parser = argparse.ArgumentParser(prog="python -m egomotion.cli.peer", description=__doc__)
    add_sequence_options(parser)
    parser.add_argument("--size", default="448x128", help="processing size WIDTHxHEIGHT or 'native' (default 448x128)")
    args = parser.parse_args(argv)
    return run_command(parser.prog, lambda: cmd_run(args, OpenCVStereoVO(OpenCVVOConfig(size=parse_size(args.size)))))


if __name__ == "__main__":
    raise SystemExit(main())
