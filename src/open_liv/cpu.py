"""What this CPU runs: the vector ISA that PyTorch's and oneDNN's kernels use, and whether bf16 is native.

Kept apart from the model so that the model and the inference backends can both ask without importing
each other.
"""

from __future__ import annotations

import os

import torch

# oneDNN's ISA names (ONEDNN_MAX_CPU_ISA), lowest first; bf16 runs natively from avx512_core_bf16 up
_ONEDNN_ISAS = ("sse41", "avx", "avx2", "avx2_vnni", "avx2_vnni_2", "avx512_core", "avx512_core_vnni",
                "avx512_core_bf16", "avx10_1_512", "avx512_core_fp16", "avx10_1_512_amx", "avx512_core_amx",
                "avx10_1_512_amx_fp16", "avx512_core_amx_fp16")
_NATIVE_BF16_ONEDNN = _ONEDNN_ISAS.index("avx512_core_bf16")


def cpu_isa() -> str:
    """The widest x86 vector ISA that PyTorch's and oneDNN's CPU kernels use in this process:
    "AMX-BF16", "AVX512-BF16", "AVX512", "AVX2" or "other" (non-x86, or older than AVX2).

    The CPU's own features, capped by ATEN_CPU_CAPABILITY (what `torch.backends.cpu.get_cpu_capability`
    reports) and by ONEDNN_MAX_CPU_ISA / DNNL_MAX_CPU_ISA, so the AVX2 path can be run on a newer CPU.
    """
    cpu = getattr(torch, "cpu", None)
    has = {name: bool(getattr(cpu, f"_is_{name}_supported", lambda: False)())
           for name in ("amx_tile", "avx512_bf16", "avx512", "avx2")}
    aten = torch.backends.cpu.get_cpu_capability().upper()
    if aten.startswith("AVX512") and has["avx512"]:
        isa = "AMX-BF16" if has["amx_tile"] else "AVX512-BF16" if has["avx512_bf16"] else "AVX512"
    elif aten.startswith("AVX") and has["avx2"]:
        isa = "AVX2"
    else:
        return "other"
    cap = (os.environ.get("ONEDNN_MAX_CPU_ISA") or os.environ.get("DNNL_MAX_CPU_ISA") or "").strip().lower()
    if cap in _ONEDNN_ISAS:
        level = _ONEDNN_ISAS.index(cap)
        if level < _ONEDNN_ISAS.index("avx2"):
            return "other"
        if level < _ONEDNN_ISAS.index("avx512_core"):
            return "AVX2"
        if level < _NATIVE_BF16_ONEDNN:
            return "AVX512"
        if level < _ONEDNN_ISAS.index("avx10_1_512_amx") and isa == "AMX-BF16":
            return "AVX512-BF16"
    return isa


def native_bf16_cpu() -> bool:
    """Whether this CPU runs bf16 matrix kernels natively (AMX-BF16 or AVX512-BF16), as `cpu_isa` sees it."""
    return cpu_isa() in ("AMX-BF16", "AVX512-BF16")
