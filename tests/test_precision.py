"""The precision choice: bf16 autocast only where the CPU multiplies bf16 natively."""
from pathlib import Path

import pytest
import torch

from mace_engine.cli.main import build_parser
from mace_engine.cli.map import config_from_args
from mace_engine.precision import bf16_from_precision, bf16_is_native, resolve_bf16


def cpu_flags() -> set[str]:
    cpuinfo = Path("/proc/cpuinfo")
    if not cpuinfo.exists():
        pytest.skip("needs /proc/cpuinfo (Linux) to read the CPU's flags independently of torch")
    line = next((l for l in cpuinfo.read_text().splitlines() if l.startswith("flags")), None)
    if line is None:
        pytest.skip("/proc/cpuinfo lists no flags on this architecture")
    return set(line.split(":", 1)[1].split())


def test_native_bf16_matches_the_cpu_flags():
    flags = cpu_flags()
    assert bf16_is_native() == bool({"amx_tile", "avx512_bf16"} & flags), (torch.backends.cpu.get_cpu_capability(),
                                                                         sorted(f for f in flags if "avx" in f or "amx" in f))


def test_explicit_choice_wins_and_auto_follows_the_cpu():
    assert resolve_bf16(True) is True and resolve_bf16(False) is False
    assert resolve_bf16(None) == bf16_is_native()
    assert [bf16_from_precision(p) for p in ("auto", "bf16", "fp32")] == [None, True, False]
    with pytest.raises(ValueError, match="precision"):
        bf16_from_precision("fp16")


@pytest.mark.parametrize("argv, expected", [([], None), (["--precision", "fp32"], False),
                                            (["--precision", "bf16"], True), (["--no-bf16"], False)])
def test_map_cli_precision(argv, expected):
    args = build_parser().parse_args(["map", "data", "-o", "m.mace", *argv])
    assert config_from_args(args).train.bf16 is expected
