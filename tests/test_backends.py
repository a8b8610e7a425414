"""Inference backends (torch, compile, OpenVINO) against fp32 eager, on a model fitted to a real video."""

import logging

import numpy as np
import pytest
import torch

import open_liv
from open_liv import backends
from open_liv import model as model_module
from open_liv.reward import RewardModel

from .conftest import EPIC_FRAMES
from .factories import fit_to_video, textured_video

TEXT = "open microwave"
needs_openvino = pytest.mark.skipif(backends.unavailable_reason("openvino") is not None,
                                    reason=str(backends.unavailable_reason("openvino")))


@pytest.fixture(scope="session")
def ov_cache(tmp_path_factory):
    """Converted models go to a fresh cache for the whole session (never the user's)."""
    with pytest.MonkeyPatch.context() as patch:
        folder = tmp_path_factory.mktemp("cache")
        patch.setenv("OPEN_LIV_CACHE", str(folder))
        yield folder


@pytest.fixture(scope="session")
def fitted(ov_cache):
    """(model, frames, fp32 eager values): a tiny-rn fitted to the EPIC clip (when ../shared is absent, a
    generated video with a natural image's texture: on a flat-colour one bf16 misses the tolerance on
    any CPU, see "bf16 on flat video" in benchmarks/RESULTS.md) so that its values rise along the video."""
    if EPIC_FRAMES.is_dir():
        from PIL import Image

        frames = np.stack([np.asarray(Image.open(p).convert("RGB")) for p in sorted(EPIC_FRAMES.glob("*.jpg"))])
    else:
        frames = textured_video(57, 128, 224)
    model = fit_to_video(frames, TEXT)
    model.precision, model.backend = "fp32", "torch"
    reference = RewardModel(model, text=TEXT).values(frames)
    assert reference[-5:].mean() - reference[:5].mean() > 0.3, "the fit failed: values do not rise"
    return model, frames, reference


def _check_tolerance(values: np.ndarray, reference: np.ndarray) -> None:
    """The documented tolerance: values within 1e-2, per-step rewards within 0.1 x mean |r_fp32|."""
    rewards, reference_rewards = np.diff(values), np.diff(reference)
    value_error = np.abs(values - reference).max()
    reward_error = np.abs(rewards - reference_rewards).max() / np.abs(reference_rewards).mean()
    assert value_error <= 1e-2 and reward_error <= 0.1, (f"max |dS| {value_error:.4f}, "
                                                         f"max |dr| / mean |r| {reward_error:.3f}")


@pytest.mark.parametrize("backend, precision", [
    ("torch", "bf16"),
    ("compile", "bf16"),
    pytest.param("openvino", "fp32", marks=needs_openvino),
    pytest.param("openvino", "bf16", marks=needs_openvino),
])
def test_backend_keeps_the_tolerance_against_fp32_eager(fitted, backend, precision, caplog):
    """Where the CPU runs bf16 natively, forced bf16 keeps the tolerance; elsewhere (AVX2) it is what a user
    who forces it gets: a warning once, then emulated bf16 within the same tolerance (torch) or fp32
    (compile, OpenVINO)."""
    model, frames, reference = fitted
    model_module._said.clear()  # as in a new process
    model.precision, model.backend = precision, backend
    native = model_module.native_bf16_cpu()
    try:
        with caplog.at_level(logging.INFO, logger="open_liv"):
            values = RewardModel(model, text=TEXT, batch_size=len(frames)).values(frames)  # one shape for compile
        assert model.inference_engine() is None  # outside inference mode: the modules themselves
        with torch.inference_mode():
            engine = model.inference_engine()
        assert engine.name == backend
        if backend == "compile":  # 57 frames ran padded in the batch-64 graph, its only compile
            assert list(engine.compile_seconds) == [64]
    finally:
        model.precision, model.backend = "fp32", "torch"
    emulated = [r.getMessage() for r in caplog.records if "is emulated" in r.getMessage()]
    assert len(emulated) == (precision == "bf16" and not native), emulated
    ran = "bf16" if precision == "bf16" and (native or backend == "torch") else "fp32"
    assert f"inference: {backend} backend, {model_module.cpu_isa()} {ran}" in caplog.text
    _check_tolerance(values, reference)
    if ran == "fp32":  # the same numerics, another runtime
        np.testing.assert_allclose(values, reference, atol=1e-4)


def test_auto_precision_is_what_the_cpu_runs_natively(fitted, monkeypatch):
    """"auto" runs bf16 only on a CPU with bf16 instructions; on one without (AVX2), plain fp32: the same
    values as the fp32 reference, bit for bit."""
    model, frames, reference = fitted
    monkeypatch.setattr(model_module, "native_bf16_cpu", lambda: False)  # as on an AVX2-only CPU
    model.precision = "auto"
    try:
        assert model.autocast_dtype() is None
        np.testing.assert_array_equal(RewardModel(model, text=TEXT).values(frames), reference)
        monkeypatch.setattr(model_module, "native_bf16_cpu", lambda: True)
        assert model.autocast_dtype() == torch.bfloat16
    finally:
        model.precision = "fp32"


@pytest.mark.parametrize("hardware, aten, onednn, isa", [
    ({"amx_tile", "avx512_bf16", "avx512", "avx2"}, "AVX512", None, "AMX-BF16"),
    ({"amx_tile", "avx512_bf16", "avx512", "avx2"}, "AVX512", "AVX2", "AVX2"),
    ({"amx_tile", "avx512_bf16", "avx512", "avx2"}, "AVX2", None, "AVX2"),
    ({"amx_tile", "avx512_bf16", "avx512", "avx2"}, "AVX512", "avx512_core_bf16", "AVX512-BF16"),
    ({"amx_tile", "avx512_bf16", "avx512", "avx2"}, "AVX512", "AVX512_CORE_VNNI", "AVX512"),
    ({"avx512", "avx2"}, "AVX512", None, "AVX512"),
    ({"avx2"}, "AVX2", None, "AVX2"),  # the AMD EPYCs of this project
    ({"avx2"}, "AVX2", "AVX512_CORE_AMX", "AVX2"),  # a cap above the CPU changes nothing
    (set(), "DEFAULT", None, "other"),
])
def test_cpu_isa_is_the_hardware_capped_by_the_kernel_variables(monkeypatch, hardware, aten, onednn, isa):
    for name in ("amx_tile", "avx512_bf16", "avx512", "avx2"):
        monkeypatch.setattr(torch.cpu, f"_is_{name}_supported", lambda name=name: name in hardware)
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: aten)
    monkeypatch.delenv("DNNL_MAX_CPU_ISA", raising=False)
    if onednn is None:
        monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    else:
        monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", onednn)
    assert model_module.cpu_isa() == isa
    native = isa in ("AMX-BF16", "AVX512-BF16")
    assert model_module.fast_dtype(torch.device("cpu")) == (torch.bfloat16 if native else None)
    assert model_module.numerics_path(torch.device("cpu"), None) == f"{isa} fp32"


@needs_openvino
def test_openvino_models_are_cached_by_weights_and_never_stale(fitted, ov_cache, caplog):
    model, frames, _ = fitted
    copy = open_liv.create_model("tiny-rn", precision="bf16", backend="openvino")
    copy.clip.load_state_dict(model.clip.state_dict())
    with torch.inference_mode():
        copy.encode_image(frames[:4])  # converts, unless the tolerance tests did already
    copy._engine = None  # as a new process would
    with torch.inference_mode(), caplog.at_level(logging.INFO, logger="open_liv.backends"):
        before = copy.encode_image(frames[:4])
        assert "converted" not in caplog.text  # read from disk
        with torch.no_grad():
            copy.clip.visual.attnpool.c_proj.weight.mul_(-1.0)  # new weights: a new conversion
        after = copy.encode_image(frames[:4])
    assert "converted" in caplog.text
    assert torch.nn.functional.cosine_similarity(after, before).max() < 0
    with torch.inference_mode():
        folder = copy.inference_engine().folder
    assert folder.parent == ov_cache / "openvino" and backends.weights_hash(copy) in folder.name


def test_auto_falls_back_to_torch_with_a_warning_and_a_named_backend_raises(monkeypatch, caplog):
    def broken(model):
        raise RuntimeError("conversion failed")

    monkeypatch.setitem(backends.ENGINES, "openvino", broken)
    monkeypatch.setattr(backends, "unavailable_reason", lambda name: None)
    monkeypatch.setenv("OPEN_LIV_BACKEND", "openvino")  # what auto picks where OpenVINO is installed
    model = open_liv.create_model("tiny-rn", precision="fp32")
    frames = torch.randint(0, 256, (2, 3, 112, 112), dtype=torch.uint8)
    with torch.inference_mode(), caplog.at_level(logging.WARNING):
        model.encode_image(frames)
        model.encode_image(frames)
        assert model.inference_engine().name == "torch"
    assert caplog.text.count("the openvino backend failed to build for tiny-rn (RuntimeError: conversion failed)") == 1
    model.backend = "openvino"
    with torch.inference_mode(), pytest.raises(RuntimeError, match="conversion failed"):
        model.encode_image(frames)


def test_backend_errors_name_the_problem(monkeypatch):
    with pytest.raises(ValueError, match="backend must be one of"):
        open_liv.create_model("tiny-rn", backend="tensorrt")
    monkeypatch.setenv("OPEN_LIV_BACKEND", "fast")
    with pytest.raises(ValueError, match="OPEN_LIV_BACKEND='fast'"):
        backends.resolve_backend("auto", torch.device("cpu"))
    monkeypatch.setattr(backends.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(RuntimeError, match=r"pip install 'open-liv\[openvino\]'"):
        backends.resolve_backend("openvino", torch.device("cpu"))
    monkeypatch.delenv("OPEN_LIV_BACKEND")
    assert backends.resolve_backend("auto", torch.device("cpu")) == "torch"  # not installed: eager


def test_auto_follows_the_benchmark_rule(monkeypatch):
    monkeypatch.delenv("OPEN_LIV_BACKEND", raising=False)
    monkeypatch.setattr(backends, "unavailable_reason", lambda name: None)  # as where OpenVINO is installed
    assert backends.resolve_backend("auto", torch.device("cpu")) == "openvino"
    assert backends.resolve_backend("auto", torch.device("cuda")) == "torch"  # the rule is for CPUs only
    assert backends.resolve_backend("compile", torch.device("cpu")) == "compile"  # a named backend is kept
    monkeypatch.setenv("OPEN_LIV_BACKEND", "torch")
    assert backends.resolve_backend("auto", torch.device("cpu")) == "torch"  # the pin wins
