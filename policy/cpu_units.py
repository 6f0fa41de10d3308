"""Which low-precision units the CPU has (Linux /proc/cpuinfo flags): they decide what bf16 and int8 gain.

Without AVX512-BF16 or AMX-BF16, bfloat16 arithmetic is emulated and slower than fp32 (docs/training.md).
"""
from __future__ import annotations

from pathlib import Path

UNITS = ("avx512_bf16", "amx_bf16", "avx512_vnni", "amx_int8")
BF16_UNITS = ("avx512_bf16", "amx_bf16")


def cpu_units(cpuinfo: Path = Path("/proc/cpuinfo")) -> list[str] | None:
    """The CPU's flags among UNITS; None where they cannot be read (not Linux)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return None
    flags = next((line.split(":", 1)[1].split() for line in text.splitlines() if line.startswith("flags")), [])
    return [f for f in UNITS if f in flags]


def bf16_emulated(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """True where the CPU is known to lack bf16 units; False where it has them or its flags are unknown."""
    units = cpu_units(cpuinfo)
    return units is not None and not any(u in units for u in BF16_UNITS)
