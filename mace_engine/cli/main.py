"""Entry point of the ``mace`` command."""
from __future__ import annotations

import argparse
import logging
import signal
import sys

from mace_engine import __version__, progress
from mace_engine.cli import bench, demo, evaluate, export, info, localize, map, splat, synth
from export.errors import AssetError
from mace_engine.errors import MaceError

COMMANDS = (synth, info, map, localize, evaluate, splat, export, bench, demo)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mace", description="MACE: localize photos in large scenes and splat them.")
    p.add_argument("--version", action="version", version=f"mace {__version__}")
    p.add_argument("--progress", choices=progress.MODES, default="bar",
                   help="progress as a bar on stderr (default), JSON lines on stdout, or none")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for cmd in COMMANDS:
        cmd.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    progress.set_mode(args.progress)
    # A terminated job (the Blender add-on's Cancel, a CI timeout) unwinds like Ctrl-C, so temporary
    # outputs are removed and child processes killed; the previous outputs stay as they were.
    signal.signal(signal.SIGTERM, lambda signum, frame: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
        return args.func(args)
    except (MaceError, AssetError) as e:
        print(f"mace {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mace {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `mace info ... | head`: the reader has what it wanted; no traceback
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit's flush cannot fail again
        return 141  # 128 + SIGPIPE, what a shell reports for a command stopped by a closed pipe
