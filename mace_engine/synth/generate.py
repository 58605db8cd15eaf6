"""``mace synth``: build a scene spec, render it with Blender in a child process, write the ACE layout.

Output (``OUT``): ``scene.json`` (the spec), ``checks.json`` (Blender's own ray casts and projections, the
denoise prefilter used), ``{train,test}/{rgb/*.png, depth/*.npy, poses/*.txt, calibration/*.txt}``. Written
atomically: an interrupted run leaves the previous ``OUT`` as it was. Resumable: the frames render into ``.OUT.partial``
beside it, which an interrupted or failed run keeps, and a rerun of the same spec renders only the frames
it lacks (the default town is an hour of CPU; a lost hour is worth the hidden folder).
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mace_engine.atomic import replace_dir
from mace_engine.data.readers.textfiles import write_matrix
from mace_engine.errors import MaceError
from mace_engine.progress import Progress
from mace_engine.synth.presets import PRESETS
from mace_engine.synth.spec import SPEC_VERSION, build_spec

log = logging.getLogger(__name__)
RENDER_SCRIPT = Path(__file__).with_name("render_blender.py")
PROGRESS_PREFIX = "@@MACE "


@dataclass(frozen=True)
class SynthConfig:
    """``blender``: a Blender executable (run as ``blender -b -P``); ``None`` runs the render script with
    ``python`` (the engine's own interpreter by default), which needs the ``bpy`` module."""

    preset: str = "tiny"
    seed: int = 0
    out: Path | None = None
    blender: str | None = None
    python: str = sys.executable
    force: bool = False


def default_cache_dir() -> Path:
    """``$MACE_CACHE`` (a directory, made absolute so logs say where) or ``~/.cache/mace``."""
    return Path(os.environ.get("MACE_CACHE", Path.home() / ".cache" / "mace")).expanduser().resolve()


def default_out(preset: str, seed: int) -> Path:
    return default_cache_dir() / "synth" / f"{preset}-seed{seed}-v{SPEC_VERSION}"


def has_spec(folder: Path, spec: dict) -> bool:
    """``folder`` holds a render (finished or not) of exactly ``spec``."""
    try:
        return json.loads((folder / "scene.json").read_text()) == spec
    except (OSError, json.JSONDecodeError):
        return False


def is_complete(out: Path, spec: dict) -> bool:
    return has_spec(out, spec) and (out / "checks.json").is_file()


def partial_dir(out: Path) -> Path:
    """Where ``out``'s frames render until all are there (hidden, beside it)."""
    return out.with_name(f".{out.name}.partial")


def _render_command(cfg: SynthConfig, spec_path: Path, out: Path) -> list[str]:
    if cfg.blender:
        return [cfg.blender, "-b", "--factory-startup", "-P", str(RENDER_SCRIPT), "--", str(spec_path), str(out)]
    return [cfg.python, str(RENDER_SCRIPT), "--", str(spec_path), str(out)]


def _run_renderer(cmd: list[str], n_frames: int, log_path: Path) -> None:
    tail: deque[str] = deque(maxlen=30)
    with Progress("render", n_frames) as bar, open(log_path, "w") as logf:
        try:
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
        except OSError as e:
            raise MaceError(f"cannot start the renderer {cmd[0]!r}: {e.strerror}") from None
        try:
            for line in proc.stdout:
                logf.write(line)
                if line.startswith(PROGRESS_PREFIX):
                    bar.update_to(json.loads(line[len(PROGRESS_PREFIX):])["done"])
                else:
                    tail.append(line.rstrip())
        except BaseException:
            proc.kill()
            raise
        finally:
            proc.wait()
    if proc.returncode != 0:
        detail = next((l for l in reversed(tail) if "Error" in l or "error" in l), tail[-1] if tail else "")
        hint = " (is the bpy module installed? pip install bpy==5.0.1, or pass --blender PATH)" \
            if "No module named 'bpy'" in "\n".join(tail) else ""
        raise MaceError(f"the renderer failed with exit code {proc.returncode}: {detail}{hint}")


def write_ace_text(spec: dict, out: Path) -> None:
    """Poses (camera-to-world, OpenCV axes) and calibration (3x3 K) files for every frame."""
    for fr in spec["frames"]:
        base = out / fr["split"]
        for sub in ("poses", "calibration"):
            (base / sub).mkdir(parents=True, exist_ok=True)
        write_matrix(base / "poses" / f"{fr['name']}.txt", np.array(fr["c2w"]))
        write_matrix(base / "calibration" / f"{fr['name']}.txt", np.array(fr["K"]))


def generate(cfg: SynthConfig) -> Path:
    """Render the scene unless an identical one is already at ``cfg.out``; returns its folder."""
    if cfg.preset not in PRESETS:
        raise MaceError(f"unknown preset {cfg.preset!r} (known: {', '.join(PRESETS)})")
    spec = build_spec(PRESETS[cfg.preset], cfg.seed)
    out = Path(cfg.out) if cfg.out else default_out(cfg.preset, cfg.seed)
    if not cfg.force and is_complete(out, spec):
        log.info("scene %s seed %d already rendered at %s", cfg.preset, cfg.seed, out)
        return out
    log.info("rendering scene %s (seed %d, %d frames) into %s", cfg.preset, cfg.seed, len(spec["frames"]), out)
    render_resumable(spec, out, cfg, fresh=cfg.force)
    return out


def render_resumable(spec: dict, out: Path, cfg: SynthConfig, fresh: bool = False,
                     extra_files: dict[str, str] | None = None) -> None:
    """Render ``spec`` into ``partial_dir(out)``, keeping the frames an earlier interrupted render of the same
    spec left there (unless ``fresh``: ``--force`` renders every frame again), then move it onto ``out``.
    ``out`` changes only when every frame is rendered; a failure keeps the partial folder when it holds a
    rendered frame (removes it when not). ``extra_files`` (file name -> text) are written into the partial
    folder before the move, so ``out`` never exists without them."""
    part = partial_dir(out)
    if part.exists() and (fresh or not has_spec(part, spec)):
        log.info("discarding %s: an unfinished render%s", part, "" if fresh else " of another spec")
        shutil.rmtree(part)
    elif part.exists():
        log.info("resuming the unfinished render in %s (%d of %d frames there)", part,
                 len(rendered_frames(part)), len(spec["frames"]))
    part.mkdir(parents=True, exist_ok=True)
    try:
        render_spec(spec, part, cfg)
    except BaseException:
        if not rendered_frames(part):
            shutil.rmtree(part, ignore_errors=True)
        raise
    for name, text in (extra_files or {}).items():
        (part / name).write_text(text)
    replace_dir(part, out)


def rendered_frames(folder: Path) -> list[Path]:
    """The frames whose depth is written: the renderer writes it last, atomically, after the PNG."""
    return sorted(folder.glob("*/depth/*.npy"))


def render_spec(spec: dict, folder: Path, cfg: SynthConfig) -> None:
    """Render every frame of ``spec`` into ``folder`` in the ACE layout, with ``scene.json`` and
    ``render.log`` beside them; the renderer is ``cfg``'s (``blender`` or ``python``) and skips the frames
    ``folder`` already holds. ``folder`` should be a partial one (``render_resumable``): a failed render
    leaves it half written."""
    spec_path = folder / "scene.json"
    spec_path.write_text(json.dumps(spec))
    write_ace_text(spec, folder)
    _run_renderer(_render_command(cfg, spec_path, folder), len(spec["frames"]), folder / "render.log")
    for fr in spec["frames"]:
        if not (folder / fr["split"] / "rgb" / f"{fr['name']}.png").is_file():
            raise MaceError(f"the renderer finished without writing {fr['split']}/rgb/{fr['name']}.png")
