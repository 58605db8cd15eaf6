"""``mace demo [--out DIR] [--quick] [--iterations N]``: the main job on the embedded default data (see
:mod:`mace_engine.demo.pipeline`)."""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from mace_engine.demo.pipeline import DemoConfig, run_demo
from mace_engine.errors import MaceError


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the main job end to end on the default synthetic scene")
    p.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder (default outputs/demo)")
    p.add_argument("--quick", action="store_true", help="smoke run on the tiny scene (a few minutes)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--iterations", type=int, default=None,
                   help="mapping steps per map, split among MACE's experts (default: the engine's, 6000; "
                        "--quick: 600). Fewer take the full-size scene through every stage in a couple of hours "
                        "on a CPU without native bf16, at coarser poses")
    p.set_defaults(func=run)


def demo_config(quick: bool, seed: int, iterations: int | None) -> DemoConfig:
    """The demo's budgets: the full run's or ``--quick``'s, with the seed and (when given) the mapping steps."""
    cfg = DemoConfig.quick() if quick else DemoConfig()
    if iterations is not None and iterations < 1:
        raise MaceError(f"--iterations must be >= 1, got {iterations}")
    its = {} if iterations is None else {"iterations": iterations}
    return dataclasses.replace(cfg, seed=seed, **its)


def run(args: argparse.Namespace) -> int:
    t0 = time.time()
    r = run_demo(demo_config(args.quick, args.seed, args.iterations), args.out)
    print("\n".join(headline(r)))
    print(f"report: {args.out / 'report.md'} (and report.html); total {time.time() - t0:.0f} s")
    return 0


def headline(r: dict) -> list[str]:
    """The lines the demo ends with: ACE / Poker / MACE, then the splats (``run_demo``'s result)."""
    rows = {row["method"]: row for row in r["localization"]}
    lines = []
    for name in ("ACE", "Poker", "MACE"):
        if name in rows:
            x = rows[name]
            median = (f"median {x['median_t_cm']:.1f} cm / {x['median_r_deg']:.2f} deg"
                      if x["median_t_cm"] != float("inf") else "median n/a (under half localized)")
            lines.append(f"{name:6s} {x['pct_localized']:.0f}% localized, {median}, "
                         f"{x['pct_25cm_2deg']:.0f}% within 25 cm / 2 deg, latency {x['latency_ms_median']:.0f} ms")
    s = r["splat"]
    said = f"splats input-view PSNR {s['input_view']['psnr']:.2f} dB"
    said += f"; held-out {s['heldout_view']['psnr']:.2f} dB" if s["heldout_view"] else ""
    merged = s.get("merged_input_view")  # merged.ply, the file a viewer opens: the views' Gaussians, fused
    return lines + [said + (f"; merged.ply at input views {merged['psnr']:.2f} dB" if merged else "")]
