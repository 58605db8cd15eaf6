import json
import subprocess
import sys

import numpy as np
import pytest

from mace_engine.cli.main import build_parser
from mace_engine.errors import MaceError
from tests.conftest import shared_path


def mace(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "mace_engine", *args], capture_output=True, text=True, timeout=timeout)


def test_help_on_every_subcommand(capsys):
    """Each subcommand's help from the parser (in this process: a subprocess each, importing torch, cost 23 s
    of CI), and the real entry point's once."""
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert {"synth", "info", "demo"} <= set(sub.choices)
    for name in sub.choices:
        with pytest.raises(SystemExit) as exit_:
            parser.parse_args([name, "--help"])
        assert exit_.value.code == 0 and "usage: mace " + name in capsys.readouterr().out
    r = mace("--help")
    assert r.returncode == 0 and all(name in r.stdout for name in sub.choices)


def test_info_json_contract_strecha():
    root = shared_path("strecha", "fountain-P11")
    r = mace("info", str(root), "--json")
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    assert data["format"] == "ace" and len(data["frames"]) == 11
    f = next(f for f in data["frames"] if f["name"] == "train/0000.jpg")
    assert set(f) >= {"name", "split", "width", "height", "K", "c2w"}
    assert np.allclose(f["K"], np.loadtxt(root / "train" / "calibration" / "0000.txt"))
    assert np.allclose(f["c2w"], np.loadtxt(root / "train" / "poses" / "0000.txt"), atol=1e-5)


def test_info_json_contract_fox_portrait():
    r = mace("info", str(shared_path("fox")), "--json", "--test-every", "0")
    data = json.loads(r.stdout)
    assert data["format"] == "transforms" and {f["split"] for f in data["frames"]} == {"train"}
    assert all((f["width"], f["height"]) == (540, 960) for f in data["frames"])


def test_info_text_tiny(tiny_scene):
    r = mace("info", str(tiny_scene))
    assert r.returncode == 0 and "format   ace" in r.stdout and "with depth" in r.stdout
    assert "; up +z (recorded)" in r.stdout  # the generator's scene.json says so


def test_info_text_fox_up_from_its_cameras():
    """instant-ngp's world is z-up; the capture does not say so, its upright cameras do."""
    r = mace("info", str(shared_path("fox")))
    assert r.returncode == 0 and "units (scale unknown); up +z (from the cameras)" in r.stdout, r.stdout


def test_a_closed_pipe_ends_quietly(tiny_scene):
    """`mace info ... | head`: the reader leaving is no error worth a traceback."""
    p = subprocess.Popen([sys.executable, "-m", "mace_engine", "info", str(tiny_scene), "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # gone before the first byte
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 141 and "Traceback" not in err and not err.strip(), err


@pytest.mark.parametrize("args", [("info", "/no/such/folder"), ("synth", "--preset", "huge")])
def test_bad_arguments_fail_cleanly(args):
    r = mace(*args)
    assert r.returncode == 2 and r.stderr.strip()


def test_demo_report_lists_the_localized_queries():
    """The report's per-method line: a method that localizes nothing says so instead of printing inf."""
    from mace_engine.demo.report import localized_lines

    frames = {"ACE": [{"localized": False, "t_err_cm": None, "r_err_deg": None}] * 3,
              "MACE": [{"localized": True, "t_err_cm": 50.0, "r_err_deg": 1.0},
                       {"localized": True, "t_err_cm": 150.0, "r_err_deg": 3.0},
                       {"localized": False, "t_err_cm": None, "r_err_deg": None}]}
    assert localized_lines(frames) == ["- ACE: 0 of 3 localized; none",
                                       "- MACE: 2 of 3 localized; median 1.00 m / 2.00 deg"]


@pytest.mark.parametrize("bench", ["core", "localization"])
def test_bench_mapping_options_reach_every_map(bench):
    """The knobs of ``mace map`` that a bench passes to all its maps; unset ones keep map's defaults, and
    the same arguments give ``mace map`` the same config."""
    from mace_engine.cli.common import mapping_config
    from mace_engine.cli.map import config_from_args
    from mace_engine.train.mapping import MapConfig

    parser = build_parser()
    knobs = ["--iterations", "7", "--batch", "1280", "--width", "256", "--buffer", "9000", "--short-side", "96",
             "--precision", "fp32", "--min-cell-std", "4", "--feature-noise", "0.5", "--seed", "3", "--depth-prior", "0",
             "--overlap", "0.5", "--blocks", "2", "--spread-targets", "8", "--balance-target", "uniform",
             "--subpixel", "parabola", "--shared-start", "0.25"]
    if bench == "localization":  # `bench core` compares its own --centres list
        knobs += ["--decoder-centres", "16"]
    cfg = mapping_config(parser.parse_args(["bench", bench, "DATA", *knobs]))
    assert cfg.triangulation.spread_px == 8.0 and MapConfig().triangulation.spread_px == 0.0
    assert cfg.triangulation.subpixel == "parabola" != MapConfig().triangulation.subpixel
    assert cfg.overlap == 0.5 and cfg.blocks == 2 and cfg.decoder_centres == (16 if bench == "localization" else MapConfig().decoder_centres)
    assert (cfg.train.iterations, cfg.train.batch, cfg.width, cfg.buffer.size, cfg.buffer.short_side) == (7, 1280, 256, 9000, 96)
    assert cfg.train.bf16 is False and cfg.buffer.min_cell_std == 4.0 and cfg.train.feature_noise == 0.5
    assert cfg.seed == cfg.train.seed == 3
    assert cfg.shared_start == 0.25 != MapConfig().shared_start
    assert cfg.balance.target == "uniform" and cfg.balance.enabled and MapConfig().balance.target == "targets"
    assert cfg.train.loss.depth_prior == 0.0 and MapConfig().train.loss.depth_prior > 0  # 0: ACE's loss
    assert config_from_args(parser.parse_args(["map", "DATA", "-o", "m.mace", *knobs])) == cfg
    default = mapping_config(parser.parse_args(["bench", bench, "DATA"]))
    assert default == MapConfig() and default.train.bf16 is None  # None: bf16 where native
    for bad in (["--overlap", "-0.1"], ["--decoder-centres", "0"], ["--blocks", "-1"], ["--spread-targets", "-1"],
                ["--shared-start", "1"], ["--shared-start", "-0.1"], ["--shared-start", "nan"]):
        with pytest.raises(MaceError, match=bad[0]):
            mapping_config(parser.parse_args(["bench", "localization", "DATA", *bad]))


def test_pose_solver_options_reach_the_config():
    """`--refine-threshold` (the tight refinement after RANSAC) defaults to the resolution-scaled one, 0 = off."""
    from mace_engine.cli.evaluate import pnp_config_from_args
    from mace_engine.localize.pnp import PnPConfig

    p = build_parser()
    for cmd in ("eval", "localize"):
        extra = ["M.mace", "D"] if cmd == "eval" else ["M.mace", "a.jpg", "-o", "p.json"]
        assert pnp_config_from_args(p.parse_args([cmd, *extra])) == PnPConfig()
        cfg = pnp_config_from_args(p.parse_args([cmd, *extra, "--refine-threshold", "0", "--threshold", "8"]))
        assert (cfg.refine_px, cfg.reproj_px) == (0.0, 8.0)


def test_report_tables_write_large_numbers_in_full():
    """Three significant digits, but a mapping time of 1002 s stays 1002 (``.3g`` printed 1e+03)."""
    from mace_engine.bench.report import markdown_table

    table = markdown_table([{"mapping_s": 1002.33, "median_t_cm": 3.7612, "median_r_deg": float("inf"), "experts": 4}],
                           ["mapping_s", "median_t_cm", "median_r_deg", "experts"])
    assert table.splitlines()[-1] == "| 1002 | 3.76 | inf | 4 |"
