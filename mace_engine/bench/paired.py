"""Two rows of ``mace bench localization`` compared query by query (its JSON's ``frames``).

Why: a table row's median is over every query, a failure counting as an infinite error, so the ratio of two
methods' medians mixes two things: which queries each localizes, and how precisely each localizes the ones
both do. On the default town with the keypoint refinement they separate cleanly (MACE's gain over ACE is
ACE's failures; on the shared queries the two land on the same pose as often as not), and this table is what
shows it from the bench's own output. Errors are the frames' ``t_err_cm`` (cm where the capture is metric,
else 1/100 of its unit) and ``r_err_deg``; a query counts as localized where its row says so. No torch here:
``mace bench paired`` runs on any saved JSON, without its maps or data.
"""
from __future__ import annotations

import math

import numpy as np

from mace_engine.errors import MaceError

#: Errors within this fraction of each other count as the same pose (the refinement often lands both
#: methods on the same solution of the same landmark matches).
SAME_REL = 0.01

#: The pairs a bench table reports where both rows are in it: MACE against each baseline and ablation.
DEFAULT_PAIRS = (("MACE", "ACE"), ("MACE", "Poker"), ("MACE", "MACE w/o ALF-LB"), ("MACE", "MACE w/o decoder"),
                 ("MACE w/o refinement", "ACE w/o refinement"))

#: What the table says, for the notes of every report that shows it.
NOTE = ("paired: two rows query by query (bench.paired): queries both / only one / neither localize, the medians "
        "over all (median_t_cm_*, failures infinite, as the bench's table) and over the queries both localize "
        "(shared_*), and on those how often each is closer by more than 1 % (a_closer / b_closer)")

COLUMNS = ["a", "b", "queries", "both", "only_a", "only_b", "neither", "median_t_cm_a", "median_t_cm_b",
           "ratio_t", "shared_median_t_cm_a", "shared_median_t_cm_b", "shared_ratio_t", "shared_median_r_deg_a",
           "shared_median_r_deg_b", "a_closer", "b_closer", "same"]


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else math.inf


def _ratio(a: float, b: float) -> float:
    """``a / b``; inf / inf and x / 0 are nan (no ratio), x / inf is 0."""
    if math.isinf(a) and math.isinf(b) or b == 0:
        return math.nan
    return a / b


def _t(frame: dict) -> float:
    return float(frame["t_err_cm"]) if frame["localized"] and frame.get("t_err_cm") is not None else math.inf


def _r(frame: dict) -> float:
    return float(frame["r_err_deg"]) if frame["localized"] and frame.get("r_err_deg") is not None else math.inf


def compare(frames_a: list[dict], frames_b: list[dict], a: str = "a", b: str = "b", same_rel: float = SAME_REL) -> dict:
    """Row ``a`` against row ``b`` over the same queries (matched by ``name``; both lists must hold the same
    ones). ``median_t_cm_*``: over all queries, failures infinite (as the table's); ``shared_*``: over the
    queries both localize; ``a_closer`` / ``b_closer``: shared queries where one's translation error is below
    the other's by more than ``same_rel`` of the larger, ``same`` the rest."""
    by_b = {f["name"]: f for f in frames_b}
    names_a = [f["name"] for f in frames_a]
    if sorted(names_a) != sorted(by_b):
        raise MaceError(f"rows {a!r} and {b!r} hold different queries ({len(frames_a)} and {len(frames_b)}: "
                        "not the same capture's queries)")
    pairs = [(f, by_b[f["name"]]) for f in frames_a]
    both = [(fa, fb) for fa, fb in pairs if fa["localized"] and fb["localized"]]
    ta, tb = [_t(fa) for fa, _ in both], [_t(fb) for _, fb in both]
    closer_a = sum(x < y and y - x > same_rel * y for x, y in zip(ta, tb))
    closer_b = sum(y < x and x - y > same_rel * x for x, y in zip(ta, tb))
    med_a, med_b = _median([_t(f) for f in frames_a]), _median([_t(f) for f in frames_b])
    sha, shb = _median(ta), _median(tb)
    return {"a": a, "b": b, "queries": len(pairs), "both": len(both),
            "only_a": sum(fa["localized"] and not fb["localized"] for fa, fb in pairs),
            "only_b": sum(fb["localized"] and not fa["localized"] for fa, fb in pairs),
            "neither": sum(not fa["localized"] and not fb["localized"] for fa, fb in pairs),
            "median_t_cm_a": med_a, "median_t_cm_b": med_b, "ratio_t": _ratio(med_a, med_b),
            "shared_median_t_cm_a": sha, "shared_median_t_cm_b": shb, "shared_ratio_t": _ratio(sha, shb),
            "shared_median_r_deg_a": _median([_r(fa) for fa, _ in both]),
            "shared_median_r_deg_b": _median([_r(fb) for _, fb in both]),
            "a_closer": closer_a, "b_closer": closer_b, "same": len(both) - closer_a - closer_b}


def paired_rows(frames_by_row: dict[str, list[dict]], pairs=DEFAULT_PAIRS) -> list[dict]:
    """``compare`` for each of ``pairs`` whose two rows are both in ``frames_by_row`` (the bench's ``frames``)."""
    return [compare(frames_by_row[a], frames_by_row[b], a, b) for a, b in pairs
            if a in frames_by_row and b in frames_by_row]


def bench_frames(data: dict, source: str) -> dict[str, list[dict]]:
    """The per-query ``frames`` of a loaded ``mace bench localization`` JSON, checked (``source`` names it in
    errors)."""
    if not isinstance(data, dict) or data.get("benchmark") != "localization":
        raise MaceError(f"{source}: not a `mace bench localization` JSON (no \"benchmark\": \"localization\")")
    frames = data.get("frames")
    if not isinstance(frames, dict) or not frames:
        raise MaceError(f"{source}: no per-query \"frames\" in it")
    for row, fs in frames.items():
        if not isinstance(fs, list) or not all(isinstance(f, dict) and {"name", "localized"} <= f.keys() for f in fs):
            raise MaceError(f"{source}: frames of row {row!r} are not a list of queries with \"name\" and \"localized\"")
    return frames


def paired_from_benches(results: list[tuple[str, dict]], pairs=None) -> list[dict]:
    """``paired_rows`` over the rows of one or more loaded bench JSONs ``(source, data)`` (several: maps built
    in separate runs on the same queries, e.g. an ablation's; a row name may appear in only one); ``pairs``:
    explicit ``(a, b)`` row names, each of which must be there, or None for the ``DEFAULT_PAIRS`` present."""
    frames, where = {}, {}
    for source, data in results:
        for row, fs in bench_frames(data, source).items():
            if row in frames:
                raise MaceError(f"row {row!r} is in both {where[row]} and {source}: give one of them")
            frames[row], where[row] = fs, source
    if pairs is None:
        return paired_rows(frames)
    missing = sorted({n for p in pairs for n in p} - set(frames))
    if missing:
        names = " and ".join(src for src, _ in results)
        raise MaceError(f"{names}: no row {', '.join(map(repr, missing))}; rows: {', '.join(map(repr, frames))}")
    return paired_rows(frames, pairs)
