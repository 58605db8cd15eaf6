"""The watch on a child's memory (export.process_memory): real child processes, real allocations, a real USD flood."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from export.process_memory import resident_bytes, run_watched
from tests.test_export_formats import damaged_usdc

REPO = Path(__file__).resolve().parents[1]

MiB = 1 << 20
# Grows by 32 MiB of written (so resident) bytes every 10 ms, to 4 GiB unless stopped.
HUNGRY = "import time\nkept = []\nfor _ in range(128):\n    kept.append(b'x' * (32 << 20))\n    time.sleep(0.01)"


def test_the_macos_and_windows_records_have_their_headers_sizes():
    """The structures the other systems fill, laid out as their C headers say (they are built here, not called)."""
    import ctypes

    from export.process_memory import _MemoryCounters, _TaskInfo

    assert ctypes.sizeof(_TaskInfo) == 96  # struct proc_taskinfo: 6 uint64 and 12 int32
    assert ctypes.sizeof(_MemoryCounters) == 8 + 8 * ctypes.sizeof(ctypes.c_size_t)  # 72 bytes on 64-bit Windows


def test_resident_bytes_of_a_child_holding_memory():
    child = subprocess.Popen([sys.executable, "-c", "import sys, time\nkept = b'x' * (300 << 20)\n"
                              "print('ready', flush=True)\ntime.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        held = resident_bytes(child.pid)
        assert held is not None and 300 * MiB <= held < 400 * MiB
    finally:
        child.kill()
        child.wait()
    assert resident_bytes(child.pid) is None  # gone: not known, not zero


def test_a_watched_child_is_stopped_past_its_ceiling():
    r = run_watched([sys.executable, "-c", HUNGRY], ceiling=256 * MiB, timeout=60)
    assert r.over_ceiling and r.returncode == -signal.SIGKILL
    assert 256 * MiB < r.peak_bytes < 1024 * MiB  # stopped within a few polls, not at 4 GiB


def test_a_watched_child_under_its_ceiling_ends_as_it_would():
    r = run_watched([sys.executable, "-c", "import sys; print('out'); sys.exit('said on stderr')"],
                    ceiling=1024 * MiB, timeout=60)
    assert (r.returncode, r.over_ceiling, r.stderr.strip()) == (1, False, "said on stderr")


def test_a_watched_child_past_its_time_is_killed():
    t0 = time.monotonic()
    with pytest.raises(subprocess.TimeoutExpired):
        run_watched([sys.executable, "-c", "import time; time.sleep(30)"], ceiling=None, timeout=0.5)
    assert time.monotonic() - t0 < 5


def test_the_watch_stops_a_usd_flood_where_no_address_space_limit_holds(tmp_path):
    """What holds the ceiling on macOS and Windows, shown on Linux: trial 65 of the suite's damaged 6 KB .usdc makes
    usd-core 26.11 fill 4.6 GiB over 15 s before its error. Read with no address-space limit, as there, the watch
    stops it at 1 GiB within seconds."""
    flood = damaged_usdc(tmp_path / "flood.usdc", 65)
    read = f"from pathlib import Path\nfrom export.usd import read_usd_here\nread_usd_here(Path({str(flood)!r}))"
    t0 = time.monotonic()
    r = run_watched([sys.executable, "-c", read], ceiling=1024 * MiB, timeout=120,
                    env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert r.over_ceiling, f"the read ended by itself (exit {r.returncode}): {r.stderr[-300:]}"
    assert r.peak_bytes < 1536 * MiB and time.monotonic() - t0 < 12
