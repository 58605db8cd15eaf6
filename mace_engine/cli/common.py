"""Options shared by several subcommands, turned into typed configs at the boundary."""
from __future__ import annotations

import argparse

from mace_engine.data import ReadOptions


def add_read_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("dataset reading")
    g.add_argument("--format", dest="data_format", default=None,
                   help="force a dataset format (ace, cambridge, colmap, transforms); default: detect")
    g.add_argument("--test-every", type=int, default=8,
                   help="formats without a split: every N-th frame (name order) goes to test; 0 = none (default 8)")
    g.add_argument("--no-undistort", action="store_true", help="do not undistort images of distorted cameras")


def read_options(args: argparse.Namespace) -> ReadOptions:
    return ReadOptions(test_every=args.test_every, undistort=not args.no_undistort)
