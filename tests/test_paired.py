"""``mace bench paired``: two rows of a localization bench compared query by query (from the JSON alone)."""
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from mace_engine.bench.paired import compare, paired_from_benches, paired_rows
from mace_engine.errors import MaceError

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


def frame(name, t_cm, r_deg=0.1):
    """A bench frame: localized with these errors, or (``t_cm`` None) not localized."""
    ok = t_cm is not None
    return {"name": name, "localized": ok, "t_err_cm": t_cm, "r_err_deg": r_deg if ok else None}


def test_compare_splits_failures_from_precision():
    """a localizes all four, b fails one; on the three both localize a is closer once, b once, and the third
    query's errors are within 1 % (the same pose)."""
    a = [frame("q0", 2.0), frame("q1", 5.0), frame("q2", 3.0, 0.2), frame("q3", 4.0)]
    b = [frame("q3", None), frame("q2", 3.02, 0.4), frame("q1", 4.0), frame("q0", 3.0)]  # order differs
    p = compare(a, b, "A", "B")
    assert (p["a"], p["b"], p["queries"], p["both"], p["only_a"], p["only_b"], p["neither"]) == ("A", "B", 4, 3, 1, 0, 0)
    assert (p["a_closer"], p["b_closer"], p["same"]) == (1, 1, 1)
    assert p["median_t_cm_a"] == 3.5 and p["median_t_cm_b"] == 3.51  # b's failure ranks as infinite
    assert p["shared_median_t_cm_a"] == 3.0 and p["shared_median_t_cm_b"] == 3.02
    assert math.isclose(p["ratio_t"], 3.5 / 3.51) and math.isclose(p["shared_ratio_t"], 3.0 / 3.02)
    assert p["shared_median_r_deg_a"] == 0.1 and p["shared_median_r_deg_b"] == 0.1
    # a method that fails more than half has an infinite median: the ratio against it is 0, two such are no ratio
    worse = [frame("q0", None), frame("q1", None), frame("q2", None), frame("q3", 1.0)]
    assert compare(a, worse)["ratio_t"] == 0.0 and math.isnan(compare(worse, worse)["ratio_t"])
    assert compare(worse, worse)["neither"] == 3 and compare(worse, worse)["same"] == 1


def test_compare_refuses_rows_of_different_runs():
    with pytest.raises(MaceError, match="different queries"):
        compare([frame("q0", 1.0)], [frame("q1", 1.0)], "MACE", "ACE")


def test_default_pairs_are_those_present():
    frames = {"ACE": [frame("q", 2.0)], "MACE": [frame("q", 1.0)], "MACE + fallback": [frame("q", 1.0)]}
    assert [(r["a"], r["b"]) for r in paired_rows(frames)] == [("MACE", "ACE")]


def test_paired_reproduces_the_readme_on_the_committed_seed0_run():
    """The README's "on the queries both localize" numbers for the seed-0 pair of the current defaults come
    out of that run's committed JSON: 107 shared queries, 65 the same pose, 21 closer each way, medians
    3.32 against 3.34 cm, and ACE's 13 failures all localized by MACE."""
    runs = [(name, json.loads((RESULTS / f"localization_default_subpixel_seed0{name}.json").read_text()))
            for name in ("", "_noalf", "_nodec")]  # the ablations' maps were built in runs of their own
    rows = {(r["a"], r["b"]): r for r in paired_from_benches(runs)}
    p = rows[("MACE", "ACE")]
    assert (p["both"], p["only_a"], p["only_b"], p["same"], p["a_closer"], p["b_closer"]) == (107, 13, 0, 65, 21, 21)
    assert (round(p["shared_median_t_cm_a"], 2), round(p["shared_median_t_cm_b"], 2)) == (3.32, 3.34)
    assert round(p["ratio_t"], 2) == 0.87 and rows[("MACE", "Poker")]["both"] == 120
    assert {("MACE", "MACE w/o ALF-LB"), ("MACE", "MACE w/o decoder")} <= set(rows)
    with pytest.raises(MaceError, match="row 'ACE' is in both"):
        paired_from_benches(runs[:1] * 2)


def mace(*args):
    return subprocess.run([sys.executable, "-m", "mace_engine", *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def test_bench_paired_cli(tmp_path):
    src = tmp_path / "bench.json"
    src.write_text(json.dumps({"benchmark": "localization", "rows": [],
                               "frames": {"ACE": [frame("q0", None), frame("q1", 4.0)],
                                          "MACE": [frame("q0", 3.0), frame("q1", 4.0)],
                                          "Poker": [frame("q0", 3.0), frame("q1", 3.5)]}}))
    out, md = tmp_path / "paired.json", tmp_path / "paired.md"
    r = mace("bench", "paired", src, "--json", out, "--markdown", md)
    assert r.returncode == 0, r.stderr
    rows = json.loads(out.read_text())["rows"]
    assert [(x["a"], x["b"], x["only_a"], x["b_closer"]) for x in rows] == [("MACE", "ACE", 1, 0), ("MACE", "Poker", 0, 1)]
    assert "| MACE | Poker | 2 | 2 |" in md.read_text()
    r = mace("bench", "paired", src, "--pairs", "Poker:ACE", "--json", out)
    assert r.returncode == 0 and [(x["a"], x["b"]) for x in json.loads(out.read_text())["rows"]] == [("Poker", "ACE")]
    # bad input: one line naming the file or the option, exit 2, the earlier output left as it was
    before = out.read_text()
    for args, words in ((("--pairs", "MACE:ACE w/o refinement"), "no row 'ACE w/o refinement'"),
                        (("--pairs", "MACE"), "--pairs: expected 'A:B,...'")):
        r = mace("bench", "paired", src, *args, "--json", out)
        assert r.returncode == 2 and words in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    (tmp_path / "notes.json").write_text('{"benchmark": "splat", "rows": []}')
    (tmp_path / "broken.json").write_text('{"benchmark": ')
    for name, words in (("notes.json", "not a `mace bench localization` JSON"), ("broken.json", "cannot read it as JSON")):
        r = mace("bench", "paired", tmp_path / name, "--json", out)
        assert r.returncode == 2 and f"{tmp_path / name}: {words}" in r.stderr, r.stderr
    assert out.read_text() == before
