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


class EngineJob:
    """One engine command in the background, read line by line (``--progress json``), so a modal operator
    (or any loop) can ``poll()`` it without blocking and ``cancel()`` it. Plain Python, no bpy."""

    def __init__(self, python: str, args: list[str]):
        import queue
        import threading

        self.command = engine_command(python, "--progress", "json", *args)
        self.proc = subprocess.Popen(self.command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: "queue.Queue[str]" = queue.Queue()
        self.stderr_tail: list[str] = []
        self.fraction = 0.0
        self.task = ""
        self.events: list[dict] = []
        self.cancelled = False
        threading.Thread(target=self._pump, args=(self.proc.stdout, True), daemon=True).start()
        threading.Thread(target=self._pump, args=(self.proc.stderr, False), daemon=True).start()

    def _pump(self, stream, is_stdout: bool) -> None:
        for line in stream:
            if is_stdout:
                self.lines.put(line)
            else:
                self.stderr_tail = (self.stderr_tail + [line.rstrip()])[-20:]

    def poll(self) -> str:
        """Read what arrived; returns "running", "done", "failed" or "cancelled"."""
        import json
        import queue

        while True:
            try:
                line = self.lines.get_nowait()
            except queue.Empty:
                break
            try:
                ev = json.loads(line)
            except ValueError:
                continue
            self.events.append(ev)
            if ev.get("event") == "progress" and ev.get("total"):
                self.task = ev.get("task", "")
                self.fraction = min(1.0, ev.get("done", 0) / ev["total"])
        code = self.proc.poll()
        if code is None:
            return "running"
        if self.cancelled:
            return "cancelled"
        return "done" if code == 0 else "failed"

    def error(self) -> str:
        lines = [l for l in self.stderr_tail if l.strip()]
        return lines[-1] if lines else f"engine exited with code {self.proc.returncode}"

    def cancel(self, grace_s: float = 5.0) -> None:
        """SIGTERM (the engine removes its temporary outputs), then kill if it does not stop."""
        self.cancelled = True
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def wait(self, timeout: float | None = None) -> str:
        self.proc.wait(timeout=timeout)
        import time

        time.sleep(0.05)  # let the reader threads drain the pipes
        return self.poll()
