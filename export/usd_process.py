"""USD files are read in a child Python, so a damaged one cannot take this process down.

usd-core trusts what a file says: of 240 seeded damages to our own 6 KB ``.usdc`` file, 2 made it crash with
SIGSEGV and 5 made it take 8-32 s and up to 16 GB before it reported the file corrupt (session 47). In Blender
either loses the user's unsaved work. The child (``python -m export.usd_process FILE OUT``, the same
interpreter and ``sys.path``) reads the file under a memory ceiling and hands back the arrays in
``OUT/splats.npz`` and the cameras in ``OUT/cameras.json``; a crash, a read over the ceiling or a hang becomes an
``AssetError`` naming the file. The ceiling is held twice: on Linux by the child's address-space limit
(:mod:`export.memory_cap`: the allocation fails at once and USD says why), everywhere by this process watching
the child's memory (:mod:`export.process_memory`) and stopping it past the same headroom plus what the child's
own Python, numpy and USD take. The price is the child's start (about 0.4 s) and one copy of the
arrays through a temporary file. In Blender (2.91 and newer) ``sys.executable`` is its bundled Python, not the
Blender binary; where it cannot be started the read falls back to this process, with a warning.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from .cameras import CameraRecord, camera_from_dict
from .errors import AssetError
from .memory_cap import LIMIT_ENV, GiB, address_space_cap, headroom_bytes
from .process_memory import run_watched
from .splats import SplatSet

log = logging.getLogger(__name__)

ARRAYS = tuple(f.name for f in dataclasses.fields(SplatSet) if f.name != "meta")  # in the constructor's order
EXIT_ASSET_ERROR, EXIT_NO_USD = 3, 4
SECONDS_BASE, SECONDS_PER_MB = 120.0, 1.0  # a sound 250 MB file reads in about 3.5 s
CRASHED = "USD crashed reading it"  # how a crash of the child begins its error (scripts/damaged_inputs.py counts them)
# What the child holds besides the read: its Python, numpy and USD take 0.11 GiB resident and 0.64 GiB of address
# space (session 63). Above the address-space limit's headroom, so that on Linux that limit, with USD's own
# message, acts first.
CHILD_BASE = 1 * GiB


def read_in_child(path: Path) -> tuple[SplatSet, list[CameraRecord]]:
    """``export.usd.read_usd_here(path)``, run in a child process; what it returns, or its error."""
    path = Path(path)
    timeout = SECONDS_BASE + SECONDS_PER_MB * path.stat().st_size / 1e6
    root = str(Path(__file__).resolve().parents[1])  # the folder holding export/, in a clone or an extension
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, *(p for p in sys.path if p and os.path.isdir(p))]))
    headroom = headroom_bytes(path)
    ceiling = None if headroom is None else headroom + CHILD_BASE
    with tempfile.TemporaryDirectory(prefix="mace-usd-") as tmp:
        try:
            r = run_watched([sys.executable, "-m", "export.usd_process", str(path.resolve()), tmp], ceiling,
                            timeout, env=env)
        except subprocess.TimeoutExpired:
            raise AssetError(path, f"USD did not finish reading it in {timeout:.0f} s") from None
        except OSError as e:  # an embedding Python whose sys.executable cannot be started
            return _read_here_instead(path, f"{sys.executable} cannot start: {e}")
        if r.over_ceiling:
            raise AssetError(path, f"USD took more than {ceiling / GiB:.1f} GiB reading it and was stopped: the file "
                                   f"is damaged, or set {LIMIT_ENV} to allow more or 0 for no limit")
        out = Path(tmp)
        _relog(out, path)
        if r.returncode == 0:
            return _load(out, path)
        if r.returncode == EXIT_ASSET_ERROR:  # the child's error, said of the path as the caller gave it
            e = json.loads((out / "error.json").read_text(encoding="utf-8"))
            raise AssetError(_as_given(e["where"], path), e["problem"])
        if r.returncode == EXIT_NO_USD:  # this process may still have one (a pxr built into Blender, say)
            return _read_here_instead(path, (out / "error.txt").read_text(encoding="utf-8"))
        if r.returncode < 0:
            raise AssetError(path, f"{CRASHED} ({_signal_name(-r.returncode)}): "
                                   "the file is damaged or not one USD can read")
        last = [line for line in r.stderr.splitlines() if line.strip()][-1:] or ["no message"]
        raise AssetError(path, f"the USD reader's process failed (exit {r.returncode}: {last[0][:200]})")


def _read_here_instead(path: Path, why: str) -> tuple[SplatSet, list[CameraRecord]]:
    """The read in this process, where no child can do it but this process has a usable pxr; else ImportError."""
    from .usd import read_usd_here, require_pxr

    try:
        require_pxr()
    except ImportError:
        raise ImportError(why) from None
    log.warning("%s: read in this process, not a child, which a damaged file can crash (%s)", path, why)
    return read_usd_here(path)


def _save(out: Path, s: SplatSet, cameras: list[CameraRecord]) -> None:
    np.savez(out / "splats.npz", **{a: getattr(s, a) for a in ARRAYS})
    (out / "cameras.json").write_text(json.dumps({"meta": s.meta, "cameras": [c.to_dict() for c in cameras]}))


def _load(out: Path, path: Path) -> tuple[SplatSet, list[CameraRecord]]:
    with np.load(out / "splats.npz", allow_pickle=False) as z:
        arrays = [z[a] for a in ARRAYS]
    d = json.loads((out / "cameras.json").read_text())
    return SplatSet(*arrays, d["meta"]), [camera_from_dict(c, str(path)) for c in d["cameras"]]


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


class _Kept(logging.Handler):
    """The child's warnings, kept to be said again by the parent's loggers (its stderr is not shown)."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.records: list[dict] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append({"name": record.name, "level": record.levelno, "msg": record.getMessage()})


def _relog(out: Path, path: Path) -> None:
    kept = out / "log.json"
    for r in json.loads(kept.read_text(encoding="utf-8")) if kept.exists() else []:
        logging.getLogger(r["name"]).log(r["level"], _as_given(r["msg"], path))


def _as_given(text: str, path: Path) -> str:
    """The child's words with the absolute path it was given put back as the caller wrote it."""
    return text.replace(str(path.resolve()), str(path))


def _no_core_file() -> None:
    """This process may crash on a damaged file, and that is handled: no core file of it in the caller's folder
    (where ``ulimit -c`` allows them and the kernel writes them to the working directory)."""
    try:
        import resource

        resource.setrlimit(resource.RLIMIT_CORE, (0, resource.getrlimit(resource.RLIMIT_CORE)[1]))
    except (ImportError, OSError, ValueError):  # Windows, or a limit this process may not change
        pass


def main(argv: list[str]) -> int:
    """The child's side: read ``argv[0]`` under the memory ceiling, write the result into folder ``argv[1]``."""
    path, out = Path(argv[0]), Path(argv[1])
    _no_core_file()
    try:
        from . import usd

        usd.require_pxr()
    except ImportError as e:
        (out / "error.txt").write_text(str(e), encoding="utf-8")
        return EXIT_NO_USD
    kept = _Kept()
    logging.getLogger().addHandler(kept)
    try:
        with address_space_cap(headroom_bytes(path)) as cap:
            s, cameras = usd.read_usd_here(path, cap)
    except AssetError as e:
        (out / "error.json").write_text(json.dumps({"where": e.where, "problem": e.problem}), encoding="utf-8")
        return EXIT_ASSET_ERROR
    finally:
        (out / "log.json").write_text(json.dumps(kept.records), encoding="utf-8")
    _save(out, s, cameras)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
