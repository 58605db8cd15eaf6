"""``mace bench NAME``: benchmarks that write JSON + a Markdown table."""
from __future__ import annotations

import argparse
from pathlib import Path

from mace_engine.bench.report import write_report


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks (JSON + Markdown)")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    h = bsub.add_parser("head-step", help="one head training step: fp32 vs bf16, conv vs matmul form")
    h.add_argument("--batch", type=int, default=5120)
    h.add_argument("--reps", type=int, default=10)
    _outputs(h)
    h.set_defaults(func=run_head_step)


def _outputs(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--markdown", type=Path, default=None)


def run_head_step(args: argparse.Namespace) -> int:
    from mace_engine.bench.head_step import run_head_step as bench

    data = bench(batch=args.batch, reps=args.reps)
    print(write_report(data, ["form", "precision", "ms_per_step", "cells_per_s", "speedup_vs_matmul_fp32"],
                       args.json, args.markdown, f"Head training step, batch {data['batch']}"))
    return 0
