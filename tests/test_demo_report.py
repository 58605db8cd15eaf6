"""The demo's report (``report.md`` / ``report.html`` and its figures) from a demo run's results: the writer
the main job ends with, on made-up numbers so it runs in a second (the demo itself takes 12 minutes and more)."""
import json

import numpy as np
import pytest

from mace_engine.bench.localization import COLUMNS
from mace_engine.bench.paired import paired_rows
from mace_engine.data.capture import Capture, Frame
from mace_engine.demo.report import write_report


def _capture(tmp_path, n_train=4, n_test=3) -> Capture:
    K = np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]])
    frames = [Frame(f"{split}/{i:04d}.png", split, tmp_path / f"{split}_{i}.png", 160, 120, K, np.eye(4))
              for split, n in (("train", n_train), ("test", n_test)) for i in range(n)]
    return Capture(root=tmp_path, format="ace", frames=frames)


def _frames(errors_cm):
    return [{"name": f"test/{i:04d}.png", "localized": e is not None, "t_err_cm": e, "r_err_deg": None if e is None else 0.1,
             "expert": i % 2} for i, e in enumerate(errors_cm)]


def test_report_shows_the_tables_figures_and_paired_comparison(tmp_path):
    out = tmp_path / "demo"
    (out / "splats").mkdir(parents=True)
    (out / "splats" / "history.json").write_text(json.dumps([{"t_s": 6.0 * i, "psnr": 20.0 + i} for i in range(20)]))
    frames = {"ACE": _frames([3.0, None, 5.0]), "MACE": _frames([2.5, 4.0, 5.0]), "Poker": _frames([2.5, 4.0, 5.0])}
    loc_table = {"rows": [{"method": m, "median_t_cm": 4.0} for m in frames], "frames": frames,
                 "paired": paired_rows(frames)}
    view = {"psnr": 31.2, "ssim": 0.91, "n": 4}
    result = {"preset": "tiny", "localization": loc_table["rows"],
              "splat": {"input_view": view, "heldout_view": None, "merged_input_view": {**view, "psnr": 17.5}, "steps": 50, "train_s": 60.0, "n_gaussians": 1234,
                        "lpips": None},
              "splat_baseline": None, "assets": {"ply": {"path": str(out / "assets" / "scene.ply"), "mb": 1.5}},
              "blend": {"ok": True, "message": ["scene.blend: 3 cameras"]}, "timings": {"total_s": 100.0}}
    write_report(out, result, loc_table, _capture(tmp_path))
    md = (out / "report.md").read_text()
    assert md.startswith("# MACE demo: synthetic `tiny` scene") and "4 mapping frames, 3 query frames (160x120)" in md
    assert "- input views: PSNR 31.20 dB" in md and "(merged.ply, the views' Gaussians fused) at input views: PSNR 17.50 dB" in md
    assert "| " + " | ".join(COLUMNS) + " |" in md
    assert "- ACE: 2 of 3 localized" in md and "- MACE: 3 of 3 localized" in md
    # MACE against ACE: both localize 2, only MACE 1; on the shared two MACE is closer once (2.5 vs 3.0)
    assert "| MACE | ACE | 2 | 1 | 0 | 0 | 4 | 5 | 3.75 | 4 | 1 | 0 | 1 |" in md
    assert "| MACE | Poker | 3 | 0 | 0 | 0 | 4 | 4 | 4 | 4 | 0 | 0 | 3 |" in md
    assert "`assets/scene.ply` (1.5 MB)" in md and "ok scene.blend: 3 cameras" in md
    for png in ("error_cdf.png", "error_by_expert.png", "psnr_vs_time.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"({png})" in md
    # a polished merged.ply says so, with the fused merge's score before it
    result["splat"]["polish"] = {"minutes": 5.0, "steps": 120, "s": 300.0,
                                 "before": {"n_gaussians": 1300, "merged_input_view": {**view, "psnr": 16.0},
                                            "merged_heldout_view": None}}
    write_report(out, result, loc_table, _capture(tmp_path))
    md = (out / "report.md").read_text()
    assert ("fused, then polished for 120 steps in 300 s; before it, PSNR 16.00 dB, SSIM 0.910 (4 views) / n/a) at "
            "input views: PSNR 17.50 dB") in md, md
    page = (out / "report.html").read_text()
    assert page.count("<table>") == 2 and '<img alt="error CDF" src="error_cdf.png"' in page
    assert "<td>MACE</td><td>ACE</td><td>2</td>" in page


def test_the_demo_ends_with_its_headline_numbers():
    """The lines ``mace demo`` prints last: each method's row, then the splats, the merged file's own score
    beside the views' (what a viewer of merged.ply sees is not what each view gives)."""
    from mace_engine.cli.demo import headline

    row = {"pct_localized": 94.0, "median_t_cm": 87.7, "median_r_deg": 5.55, "pct_25cm_2deg": 25.0,
           "latency_ms_median": 35.0}
    r = {"localization": [{"method": "ACE", **row, "median_t_cm": float("inf")}, {"method": "MACE", **row}],
         "splat": {"input_view": {"psnr": 41.61}, "heldout_view": None, "merged_input_view": {"psnr": 20.0}}}
    assert headline(r) == ["ACE    94% localized, median n/a (under half localized), 25% within 25 cm / 2 deg, latency 35 ms",
                           "MACE   94% localized, median 87.7 cm / 5.55 deg, 25% within 25 cm / 2 deg, latency 35 ms",
                           "splats input-view PSNR 41.61 dB; merged.ply at input views 20.00 dB"]


def test_demo_budgets_from_the_command_line():
    """``mace demo --iterations N`` scales the mapping of the full-size scene (or of ``--quick``'s) and
    nothing else; a step count below 1 is refused before anything renders."""
    from mace_engine.cli.demo import demo_config
    from mace_engine.cli.main import build_parser
    from mace_engine.demo.pipeline import DemoConfig
    from mace_engine.errors import MaceError

    args = build_parser().parse_args(["demo", "--iterations", "1200", "--seed", "3"])
    cfg = demo_config(args.quick, args.seed, args.iterations)
    assert (cfg.preset, cfg.iterations, cfg.seed) == ("default", 1200, 3)
    assert cfg.splat_minutes == DemoConfig().splat_minutes and cfg.polish_minutes == DemoConfig().polish_minutes
    assert demo_config(False, 0, None) == DemoConfig()
    quick = demo_config(True, 0, 200)
    assert (quick.preset, quick.iterations) == ("tiny", 200) and quick.splat_views == DemoConfig.quick().splat_views
    with pytest.raises(MaceError, match="--iterations must be >= 1, got 0"):
        demo_config(False, 0, 0)
