"""Which low-precision units the CPU has (Linux /proc/cpuinfo flags): they decide what bf16 and int8 gain.

Without AVX512-BF16 or AMX-BF16, bfloat16 kernels are emulated and slower than fp32 (docs/training.md).
"""
from __future__ import annotations

from pathlib import Path

UNITS = ("avx512_bf16", "amx_bf16", "avx512_vnni", "avx_vnni", "amx_int8")
BF16_UNITS = ("avx512_bf16", "amx_bf16")
INT8_DOT_UNITS = ("avx512_vnni", "avx_vnni", "amx_int8")


def first_processor(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict[str, str] | None:
    """The first processor's fields ("model name", "cpu family", "flags", ...); None where they cannot be read."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return None
    lines = text.split("\n\n")[0].splitlines()
    return {k.strip(): v.strip() for k, sep, v in (line.partition(":") for line in lines) if sep}


def cpu_units(cpuinfo: Path = Path("/proc/cpuinfo")) -> list[str] | None:
    """The CPU's flags among UNITS; None where they cannot be read (not Linux)."""
    info = first_processor(cpuinfo)
    if info is None:
        return None
    flags = info.get("flags", "").split()
    return [f for f in UNITS if f in flags]


def bf16_emulated(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """True where the CPU is known to lack bf16 units; False where it has them or its flags are unknown."""
    return _known_to_lack(BF16_UNITS, cpuinfo)


def int8_dot_emulated(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """True where the CPU is known to lack int8 dot-product units (VNNI, AMX-INT8): there x86 int8 kernels
    multiply u8 by s8 with VPMADDUBSW, whose 16-bit sums of pairs can saturate; False where it has them or its
    flags are unknown."""
    return _known_to_lack(INT8_DOT_UNITS, cpuinfo)


def _known_to_lack(group: tuple[str, ...], cpuinfo: Path) -> bool:
    units = cpu_units(cpuinfo)
    return units is not None and not any(u in units for u in group)
