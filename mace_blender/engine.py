"""Talking to the engine: a subprocess ``PYTHON -m mace_engine ...`` (no bpy, no torch here)."""
from __future__ import annotations

import os
import subprocess


def engine_command(python: str, *args: str) -> list[str]:
    return [python, "-m", "mace_engine", *args]


def check_engine(python: str, timeout: float = 60.0) -> tuple[bool, str]:
    """(ok, message): the engine's version, or a clear reason why it cannot be run."""
    if not python:
        return False, "engine Python is not set (add-on preferences)"
    if os.path.sep in python and not os.path.isfile(python):
        return False, f"engine not found at {python}"
    try:
        r = subprocess.run(engine_command(python, "--version"), capture_output=True, text=True, timeout=timeout)
    except FileNotFoundError:
        return False, f"engine not found at {python}"
    except subprocess.TimeoutExpired:
        return False, f"engine at {python} did not answer within {timeout:.0f} s"
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["no output"])[-1]
        return False, f"engine at {python} failed: {last}"
    return True, r.stdout.strip()
