"""The demo's report: ``report.md`` and ``report.html`` beside the figures they show."""
from __future__ import annotations

import html
import json
import re
from pathlib import Path

import numpy as np

from mace_engine.atomic import atomic_file
from mace_engine.bench.localization import COLUMNS
from mace_engine.bench.paired import NOTE as PAIRED_NOTE
from mace_engine.bench.report import markdown_table
from mace_engine.bench.splat_speed import plot_curves


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    with atomic_file(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    _plt().close(fig)


def error_cdf(frames: dict, path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, rows in frames.items():
        e = np.sort([r["t_err_cm"] if r["localized"] else np.inf for r in rows])
        ax.step(e, np.arange(1, len(e) + 1) / len(e) * 100, where="post", label=name)
    ax.set_xscale("log")
    ax.set_xlabel("translation error (cm)")
    ax.set_ylabel("% of queries")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    _save(fig, path)


def error_by_expert(rows: list[dict], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    ok = [r for r in rows if r["localized"]]
    ax.scatter([r["expert"] + np.random.default_rng(i).uniform(-0.15, 0.15) for i, r in enumerate(ok)],
               [r["t_err_cm"] for r in ok], s=12)
    ax.set_yscale("log")
    ax.set_xlabel("routed expert")
    ax.set_ylabel("translation error (cm)")
    ax.set_title("MACE: per-query error by routed expert")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, path)


def localized_lines(frames: dict) -> list[str]:
    """One line per method: how many queries are localized and their median errors."""
    out = []
    for name, rows in frames.items():
        ok = [r for r in rows if r["localized"]]
        med = (f"median {np.median([r['t_err_cm'] for r in ok]) / 100:.2f} m / "
               f"{np.median([r['r_err_deg'] for r in ok]):.2f} deg" if ok else "none")
        out.append(f"- {name}: {len(ok)} of {len(rows)} localized; {med}")
    return out


#: The paired table's columns the report shows (``bench.paired``; the JSON has them all).
PAIRED_SHOWN = ["a", "b", "both", "only_a", "only_b", "neither", "median_t_cm_a", "median_t_cm_b",
                "shared_median_t_cm_a", "shared_median_t_cm_b", "a_closer", "b_closer", "same"]


def paired_lines(paired: list[dict] | None) -> list[str]:
    """MACE against each other row query by query (the bench's ``paired``), or nothing where it has none."""
    if not paired:
        return []
    return [f"Query by query ({PAIRED_NOTE}; cm):", "", markdown_table(paired, PAIRED_SHOWN)]


def _baseline_lines(b: dict | None) -> list[str]:
    if not b:
        return []
    held = f"{b['heldout_psnr']:.2f} dB" if b["heldout_psnr"] is not None else "n/a"
    return [f"- per-scene 3DGS from the same points, same rasterizer, {b['budget_min']:g} min ({b['steps']} steps, "
            f"{b['n_gaussians']} Gaussians): input views PSNR {b['input_psnr']:.2f} dB, SSIM {b['input_ssim']:.3f}; "
            f"held-out {held}"]


def _polish_words(p: dict | None) -> str:
    """How merged.ply was polished, and what it scored before (the fused merge as it was)."""
    if not p or not p.get("steps"):
        return ""
    b = p["before"]
    return (f", then polished for {p['steps']} steps in {p['s']:.0f} s; before it, "
            f"{_fmt(b.get('merged_input_view'))} / {_fmt(b.get('merged_heldout_view'))}")


def _fmt(d: dict | None) -> str:
    return "n/a" if not d else f"PSNR {d['psnr']:.2f} dB, SSIM {d['ssim']:.3f} ({d['n']} views)"


def write_report(out: Path, result: dict, loc_table: dict, capture, baseline_history: list[dict] | None = None) -> None:
    error_cdf(loc_table["frames"], out / "error_cdf.png")
    error_by_expert(loc_table["frames"]["MACE"], out / "error_by_expert.png")
    history = json.loads((out / "splats" / "history.json").read_text())
    if history:
        curves = {"feed-forward head": history} | ({"per-scene 3DGS": baseline_history} if baseline_history else {})
        plot_curves(curves, out / "psnr_vs_time.png")
    s = result["splat"]
    t = result["timings"]
    md = [f"# MACE demo: synthetic `{result['preset']}` scene", "",
          f"{len(capture.split('train'))} mapping frames, {len(capture.split('test'))} query frames "
          f"({capture.frames[0].width}x{capture.frames[0].height}); ground truth from the generator.", "",
          "## Localization (test queries)", "", markdown_table(result["localization"], COLUMNS),
          "Poker runs the MACE map's experts, all of them, and keeps the most inliers. "
          "`active_mb`: weights used per query. Medians count a query that is not localized as infinitely "
          "wrong (`inf` when fewer than half are localized); over the localized ones:", "",
          *localized_lines(loc_table["frames"]), "", *paired_lines(loc_table.get("paired")),
          "![routing](routing.png)", "", "![error CDF](error_cdf.png) ![error by expert](error_by_expert.png)", "",
          "## Gaussian splats (feed-forward head, frozen MACE localizer)", "",
          f"- input views: {_fmt(s['input_view'])}", f"- held-out views: {_fmt(s['heldout_view'])}",
          f"- the merged scene (merged.ply, the views' Gaussians fused{_polish_words(s.get('polish'))}) at input "
          f"views: {_fmt(s.get('merged_input_view'))}; at held-out views: {_fmt(s.get('merged_heldout_view'))}",
          f"- {s['steps']} head steps in {s['train_s']:.0f} s; merged scene {s['n_gaussians']} Gaussians",
          f"- LPIPS: {s['lpips']}", *_baseline_lines(result.get("splat_baseline")), "", "photo | render | error x4 (input view, held-out view):", "",
          "![input](splats/input_view.png)", "", "![held-out](splats/heldout_view.png)", "",
          "![PSNR vs time](psnr_vs_time.png)", "", "## Assets", ""]
    md += [f"- `{Path(a['path']).relative_to(out)}` ({a['mb']:.1f} MB)" for a in result["assets"].values()]
    md += [f"- `scene.blend` (cameras + splats through the add-on's code): "
           f"{'ok' if result['blend']['ok'] else 'FAILED'} {' '.join(result['blend']['message'])}", "",
           "## Time", ""]
    md += [f"- {k[:-2]}: {v:.0f} s" for k, v in t.items()]
    text = "\n".join(md) + "\n"
    with atomic_file(out / "report.md", "w") as f:
        f.write(text)
    with atomic_file(out / "report.html", "w") as f:
        f.write(_html(text))


def _html(md: str) -> str:
    """A plain HTML rendering of the report's small Markdown subset (headings, lists, tables, images)."""
    out, in_table = ["<!doctype html><meta charset=utf-8><title>MACE demo</title>"
                     "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto}"
                     "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:3px 6px}</style>"], False
    for line in md.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            if set("".join(cells)) <= set("-"):
                continue
            if not in_table:
                out.append("<table>")
                in_table = True
                out.append("<tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in cells) + "</tr>")
            else:
                out.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
            continue
        if in_table:
            out.append("</table>")
            in_table = False
        line = re.sub(r"!\[([^\]]*)\]\(([^)]+)\)", r'<img alt="\1" src="\2" style="max-width:100%">', html.escape(line, quote=False))
        if line.startswith("# "):
            out.append(f"<h1>{line[2:]}</h1>")
        elif line.startswith("## "):
            out.append(f"<h2>{line[3:]}</h2>")
        elif line.startswith("- "):
            out.append(f"<li>{line[2:]}</li>")
        elif line:
            out.append(f"<p>{line}</p>")
    return "\n".join(out) + "\n"
