"""The ``kltaichi`` command line: thin, it parses, calls the library and reports."""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kltaichi", description="Density-driven multi-agent formation control "
                                     "(Voronoi coverage + KL divergence) on Taichi kernels.")
    sub = parser.add_subparsers(dest="command", required=True)
    from . import bench

    bench.add_arguments(sub.add_parser("bench", help="time the grid engine against the NumPy/SciPy reference",
                                       description=bench.__doc__,
                                       formatter_class=argparse.RawDescriptionHelpFormatter))
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "bench":
        from . import bench

        return bench.run(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
