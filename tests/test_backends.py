"""Inference backends (torch, compile, OpenVINO) against fp32 eager, on a model fitted to a real video."""

import logging

import numpy as np
import pytest
import torch

import open_liv
from open_liv import backends
from open_liv.reward import RewardModel

from .conftest import EPIC_FRAMES
from .factories import fit_to_video, video_frames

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
    """(model, frames, fp32 eager values): a tiny-rn fitted to the EPIC clip (a generated video when
    ../shared is absent) so that its values rise along the video."""
    if EPIC_FRAMES.is_dir():
        from PIL import Image

        frames = np.stack([np.asarray(Image.open(p).convert("RGB")) for p in sorted(EPIC_FRAMES.glob("*.jpg"))])
    else:
        frames = video_frames(57, 128, 224)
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
def test_backend_keeps_the_tolerance_against_fp32_eager(fitted, backend, precision):
    model, frames, reference = fitted
    model.precision, model.backend = precision, backend
    try:
        values = RewardModel(model, text=TEXT, batch_size=len(frames)).values(frames)  # one shape for compile
        assert model.inference_engine() is None  # outside inference mode: the modules themselves
        with torch.inference_mode():
            engine = model.inference_engine()
        assert engine.name == backend
        if backend == "compile":  # 57 frames ran padded in the batch-64 graph, its only compile
            assert list(engine.compile_seconds) == [64]
    finally:
        model.precision, model.backend = "fp32", "torch"
    _check_tolerance(values, reference)
    if precision == "fp32":  # the same numerics, another runtime
        np.testing.assert_allclose(values, reference, atol=1e-4)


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
