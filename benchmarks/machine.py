"""The machine a benchmark ran on, its peak FLOP/s per numerics path, and a model's FLOPs: so that a
ratio or an absolute figure means something on any CPU.

Peak = cores x clock x FLOP per cycle per core, with FLOP per cycle from the ISA that
`open_liv.model.cpu_isa` reports (the CPU's features capped by ATEN_CPU_CAPABILITY and
ONEDNN_MAX_CPU_ISA) and the numerics path:
  fp32 on AVX2          2 FMA units x 8 lanes x 2 FLOP    =   32
  fp32 on AVX-512       2 FMA units x 16 lanes x 2 FLOP   =   64
  bf16 on AVX512-BF16   2 units x 16 lanes x 2 pairs x 2  =  128  (vdpbf16ps)
  bf16 on AMX-BF16      1 tile unit                       = 1024  (Intel's figure for TMUL)
  bf16 without those    emulated: counted at the fp32 peak
The clock is the highest `cpu MHz` in /proc/cpuinfo (the nominal clock in a VM; turbo can pass it),
cores are torch's threads. Two FMA units per core is what the Xeons (Sapphire Rapids and later) and
the EPYCs (Zen 2 and later, 256-bit) of this project have; a CPU with one halves its real peak.
FLOPs are counted by `torch.utils.flop_counter` (convolutions and matrix products, 2 per
multiply-add); elementwise work (BatchNorm, activations, softmax) is not counted, so a small model's
fraction of peak understates how busy the machine is.
"""

from __future__ import annotations

import platform
from pathlib import Path

import torch

from open_liv.model import cpu_isa

FLOP_PER_CYCLE = {("AVX2", "fp32"): 32, ("AVX512", "fp32"): 64, ("AVX512-BF16", "fp32"): 64,
                  ("AMX-BF16", "fp32"): 64, ("AVX512-BF16", "bf16"): 128, ("AMX-BF16", "bf16"): 1024}


def clock_ghz() -> float | None:
    """The highest `cpu MHz` of /proc/cpuinfo in GHz (None where there is none)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return None
    mhz = [float(line.split(":")[1]) for line in lines if line.startswith("cpu MHz")]
    return max(mhz) / 1000 if mhz else None


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def peak_gflops(dtype: str) -> float | None:
    """The machine's peak GFLOP/s for the "fp32" or "bf16" path (see the module docstring)."""
    isa, ghz = cpu_isa(), clock_ghz()
    per_cycle = FLOP_PER_CYCLE.get((isa, dtype)) or FLOP_PER_CYCLE.get((isa, "fp32"))
    if per_cycle is None or ghz is None:
        return None
    return torch.get_num_threads() * ghz * per_cycle


def describe() -> str:
    """One line: the CPU, its ISA as the kernels see it, threads, clock, peaks and torch's version."""
    ghz, isa = clock_ghz(), cpu_isa()
    paths = ("fp32", "bf16") if (isa, "bf16") in FLOP_PER_CYCLE else ("fp32",)
    peaks = ", ".join(f"{d} peak {p:.0f} GFLOP/s" for d in paths if (p := peak_gflops(d)) is not None)
    clock = f"{ghz:.2f} GHz" if ghz else "? GHz"
    return f"{cpu_name()}: ISA {isa}, {torch.get_num_threads()} threads at {clock}, {peaks}; torch {torch.__version__}"


def count_gflop(fn, *args, **kwargs) -> float:
    """GFLOP of one call of `fn` (its backward too, if it runs one), counted by torch's flop counter."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn(*args, **kwargs)
    return counter.get_total_flops() / 1e9


def machine_fraction(gflops: float, dtype: str) -> str:
    """`gflops` as a percentage of the peak of `dtype`'s path ("?" where the peak is unknown)."""
    peak = peak_gflops(dtype)
    return "?" if not peak else f"{100 * gflops / peak:.1f} %"
