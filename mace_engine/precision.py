"""Which float precision the expert heads run in on this CPU.

bf16 autocast is only fast where the CPU multiplies bf16 matrices natively (Intel AMX or AVX-512 BF16);
elsewhere oneDNN emulates it. ``mace bench head-step`` (batch 5120, width 512, 2 cores), measured in one
run per machine: with AMX, bf16 76 ms vs fp32 257 ms per step (3.4x faster); on an AMD EPYC with AVX-512
BF16 and no AMX, 287 vs 605 ms (2.1x faster); on an AVX2-only AMD EPYC,
bf16 16 s vs fp32 0.95 s (17x slower). So the default (``None``) is bf16 only where it is native.
"""
from __future__ import annotations

import functools

import torch

PRECISIONS = ("auto", "bf16", "fp32")


@functools.lru_cache(maxsize=1)
def bf16_is_native() -> bool:
    """True when torch reports AMX tiles or AVX-512 BF16 on this CPU (False if it cannot tell)."""
    checks = (getattr(torch.cpu, "_is_amx_tile_supported", None), getattr(torch.cpu, "_is_avx512_bf16_supported", None))
    try:
        return any(bool(c()) for c in checks if c is not None)
    except RuntimeError:  # a torch build without the probes: fp32 is always correct, only maybe slower
        return False


def resolve_bf16(requested: bool | None) -> bool:
    """``requested`` if given, else whether bf16 is native here."""
    return bf16_is_native() if requested is None else bool(requested)


def precision_name(requested: bool | None) -> str:
    """``"bf16"`` or ``"fp32"``: what a config's ``bf16`` field resolves to here (for reports)."""
    return "bf16" if resolve_bf16(requested) else "fp32"


def bf16_from_precision(precision: str) -> bool | None:
    """CLI ``--precision auto|bf16|fp32`` -> the configs' ``bf16`` field (None = auto)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return None if precision == "auto" else precision == "bf16"


def torch_cpu_capability() -> str:
    """The vector ISA torch dispatches to here (e.g. ``AVX2``, ``AVX512``)."""
    return torch.backends.cpu.get_cpu_capability()


def describe(bf16: bool) -> str:
    """For logs: the precision and why."""
    native = bf16_is_native()
    cap = torch_cpu_capability()
    if bf16:
        return f"bf16 autocast ({'native' if native else 'EMULATED, slow'} on this CPU, {cap})"
    return f"float32 ({'bf16 would be native here' if native else f'no native bf16 on this CPU, {cap}'})"
