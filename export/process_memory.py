"""How much memory another process holds, and a child run that is stopped when it holds too much.

Read with the standard library alone (Blender's Python has no psutil). Linux reads ``/proc/PID/statm``; macOS
asks libproc for the task's resident size (``proc_pidinfo`` with ``PROC_PIDTASKINFO``, as psutil does); Windows
asks for the process's private bytes (``K32GetProcessMemoryInfo``: what it has allocated, the measure that grows
when a reader fills memory). Anything else, or a process that is gone or may not be asked, gives None: callers
treat that as "not known", never as zero.

The watch is what holds a reader's memory where no address-space limit can (macOS and Windows:
:mod:`export.memory_cap` is Linux only). It polls, so a reader filling memory at 0.3 GB/s (a damaged ``.usdc``,
session 63) gets about one poll's worth (15 MB) past the ceiling before it is stopped.
"""
from __future__ import annotations

import ctypes
import dataclasses
import functools
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

POLL_S = 0.05

_PROC_PIDTASKINFO = 4
_PROCESS_QUERY_LIMITED_INFORMATION, _PROCESS_VM_READ = 0x1000, 0x0010


class _TaskInfo(ctypes.Structure):  # struct proc_taskinfo, <sys/proc_info.h>
    _fields_ = [(name, ctypes.c_uint64) for name in (
        "virtual_size", "resident_size", "total_user", "total_system", "threads_user", "threads_system")] + [
        (name, ctypes.c_int32) for name in (
            "policy", "faults", "pageins", "cow_faults", "messages_sent", "messages_received", "syscalls_mach",
            "syscalls_unix", "csw", "threadnum", "numrunning", "priority")]


class _MemoryCounters(ctypes.Structure):  # PROCESS_MEMORY_COUNTERS, <psapi.h>
    _fields_ = [("cb", ctypes.c_uint32), ("page_fault_count", ctypes.c_uint32)] + [
        (name, ctypes.c_size_t) for name in (
            "peak_working_set", "working_set", "quota_peak_paged_pool", "quota_paged_pool",
            "quota_peak_non_paged_pool", "quota_non_paged_pool", "pagefile_usage", "peak_pagefile_usage")]


def resident_bytes(pid: int) -> int | None:
    """The memory process ``pid`` holds now, in bytes (resident on Linux and macOS, private on Windows), or None."""
    try:
        if sys.platform.startswith("linux"):
            return int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        if sys.platform == "darwin":
            return _darwin(pid)
        if sys.platform == "win32":
            return _windows(pid)
    except (OSError, ValueError, IndexError, AttributeError, ctypes.ArgumentError):  # gone, not ours, no such call
        return None
    return None


@functools.cache
def _libproc():
    lib = ctypes.CDLL("/usr/lib/libproc.dylib")
    lib.proc_pidinfo.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_uint64, ctypes.c_void_p, ctypes.c_int]
    lib.proc_pidinfo.restype = ctypes.c_int
    return lib


def _darwin(pid: int) -> int | None:
    info = _TaskInfo()
    size = ctypes.sizeof(info)
    if _libproc().proc_pidinfo(pid, _PROC_PIDTASKINFO, 0, ctypes.byref(info), size) != size:
        return None
    return int(info.resident_size)


@functools.cache
def _kernel32():
    from ctypes import wintypes

    lib = ctypes.WinDLL("kernel32")
    lib.OpenProcess.argtypes = [wintypes.DWORD, wintypes.BOOL, wintypes.DWORD]
    lib.OpenProcess.restype = wintypes.HANDLE
    lib.K32GetProcessMemoryInfo.argtypes = [wintypes.HANDLE, ctypes.c_void_p, wintypes.DWORD]
    lib.K32GetProcessMemoryInfo.restype = wintypes.BOOL
    lib.CloseHandle.argtypes = [wintypes.HANDLE]
    return lib


def _windows(pid: int) -> int | None:
    kernel32 = _kernel32()
    handle = kernel32.OpenProcess(_PROCESS_QUERY_LIMITED_INFORMATION | _PROCESS_VM_READ, False, pid)
    if not handle:
        return None
    try:
        counters = _MemoryCounters()
        counters.cb = ctypes.sizeof(counters)
        if not kernel32.K32GetProcessMemoryInfo(handle, ctypes.byref(counters), counters.cb):
            return None
        return int(counters.pagefile_usage)
    finally:
        kernel32.CloseHandle(handle)


@dataclasses.dataclass(frozen=True)
class Finished:
    """How a watched child ended: its exit status (negative: the signal that ended it, on POSIX), its stderr,
    the most memory it was seen to hold (bytes; 0 where it could not be read) and whether the watch stopped it."""

    returncode: int
    stderr: str
    peak_bytes: int
    over_ceiling: bool


def run_watched(cmd: list[str], ceiling: int | None, timeout: float, env: dict | None = None) -> Finished:
    """``cmd`` run to its end, or killed once it holds more than ``ceiling`` bytes (None: no ceiling, only the
    clock); past ``timeout`` seconds it is killed and ``subprocess.TimeoutExpired`` raised. Its stdout is dropped.
    An exception here (Ctrl+C included) kills it too, so no reader is left running."""
    deadline = time.monotonic() + timeout
    peak, over = 0, False
    with tempfile.TemporaryFile() as err:  # a file, not a pipe: a pipe nobody reads while polling can fill and block
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=err)
        try:
            while True:
                try:
                    returncode = proc.wait(timeout=POLL_S)
                    break
                except subprocess.TimeoutExpired:
                    pass
                held = resident_bytes(proc.pid)
                peak = max(peak, held or 0)
                if ceiling is not None and held is not None and held > ceiling:
                    over = True
                    proc.kill()
                    returncode = proc.wait()
                    break
                if time.monotonic() > deadline:
                    raise subprocess.TimeoutExpired(cmd, timeout)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        err.seek(0)
        return Finished(returncode, err.read().decode(errors="replace"), peak, over)
