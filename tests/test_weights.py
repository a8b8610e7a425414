"""Foreign weights: released LIV, LIV snapshots, OpenAI CLIP, open_clip files; and their errors."""

import argparse
import hashlib
import warnings

import open_clip
import pytest
import torch
from open_clip.model import convert_weights_to_fp16
from safetensors.torch import save_file

import open_liv
from open_liv import weights
from open_liv.weights import CheckpointError


def tiny_state(arch="tiny-rn", seed=0):
    """A state dict as open_clip writes it (contiguous: a CPU model's conv weights are channels_last)."""
    torch.manual_seed(seed)
    return {k: v.contiguous() for k, v in open_liv.create_model(arch, precision="fp32").clip.state_dict().items()}


def frames(n=2, size=112, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8, generator=g)


def test_released_liv_layout_rn50_matches_open_clip(tmp_path):
    """A file laid out like the released LIV model.pt: {"liv": ...}, module.model. keys, partly fp16."""
    torch.manual_seed(0)
    reference = open_clip.create_model("RN50-quickgelu").eval()
    half = open_clip.create_model("RN50-quickgelu").eval()
    half.load_state_dict(reference.state_dict())
    convert_weights_to_fp16(half)  # OpenAI's own partial conversion: conv/linear/attention in fp16
    state = half.state_dict()
    assert {torch.float16, torch.float32} <= {v.dtype for v in state.values()}
    path = tmp_path / "model.pt"
    torch.save({"liv": {f"module.model.{k}": v for k, v in state.items()}}, path)

    model = open_liv.create_model("RN50", pretrained=path, precision="fp32")
    x = frames(2, size=224)
    rounded = open_clip.create_model("RN50-quickgelu").eval()
    rounded.load_state_dict({k: v.float() for k, v in state.items()})
    with torch.inference_mode():
        ours = model.encode_image(x)
        pixels = model.preprocess(x)
        same_weights = rounded.encode_image(pixels)
        full_precision = reference.encode_image(pixels)
        text_ours = model.encode_text(["open microwave"])
        text_ref = reference.encode_text(open_clip.tokenize(["open microwave"]))
    torch.testing.assert_close(ours, same_weights, atol=1e-5, rtol=1e-5)
    # against the fp32 originals, only fp16 rounding of the weights separates the two
    assert torch.nn.functional.cosine_similarity(ours, full_precision).min() > 0.999
    assert torch.nn.functional.cosine_similarity(text_ours, text_ref).min() > 0.999


def test_liv_training_snapshot_layout(tmp_path):
    state = tiny_state()
    path = tmp_path / "snapshot_100.pt"
    torch.save({"liv": {f"model.{k}": v.half() for k, v in state.items()},
                "optimizer": {"state": {}, "param_groups": [{"lr": 1e-5, "params": [0, 1]}]},
                "global_step": 100}, path)
    model = open_liv.create_model("tiny-rn", pretrained=path, precision="fp32")
    loaded = model.clip.state_dict()
    assert all(torch.equal(loaded[k], v.half().float()) for k, v in state.items())


def test_openai_plain_state_dict_with_extra_entries(tmp_path):
    state = tiny_state()
    state = {**state, "input_resolution": torch.tensor(112), "context_length": torch.tensor(77),
             "vocab_size": torch.tensor(49408)}
    path = tmp_path / "clip.pt"
    torch.save(state, path)
    model = open_liv.create_model("tiny-rn", pretrained=path, precision="fp32")
    assert torch.equal(model.clip.visual.conv1.weight, state["visual.conv1.weight"])


def test_open_clip_training_checkpoint_and_safetensors(tmp_path):
    state = tiny_state()
    ckpt = tmp_path / "epoch_3.pt"
    torch.save({"epoch": 3, "name": "run", "state_dict": {f"module.{k}": v for k, v in state.items()}}, ckpt)
    st = tmp_path / "open_clip_model.safetensors"
    save_file(state, str(st))
    for path in (ckpt, st):
        model = open_liv.create_model("tiny-rn", pretrained=path, precision="fp32")
        assert all(torch.equal(model.clip.state_dict()[k], v) for k, v in state.items())


def torchscript_file(tmp_path):
    model = open_liv.create_model("tiny-rn", precision="fp32")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace_module(model.clip, {"encode_image": (torch.randn(1, 3, 112, 112),),
                                                     "encode_text": (model.tokenize(["a"]),)})
    path = tmp_path / "RN50-like.pt"
    torch.jit.save(traced, str(path))
    return model, path


def test_torchscript_needs_explicit_opt_in(tmp_path):
    original, path = torchscript_file(tmp_path)
    with pytest.raises(CheckpointError, match="TorchScript archive.*allow_torchscript=True"):
        open_liv.create_model("tiny-rn", pretrained=path)
    model = open_liv.create_model("tiny-rn", pretrained=path, allow_torchscript=True, precision="fp32")
    x = frames()
    with torch.inference_mode():
        torch.testing.assert_close(model.encode_image(x), original.encode_image(x), atol=0, rtol=0)


def test_wrong_architecture_names_what_the_file_looks_like(tmp_path):
    path = tmp_path / "vit.pt"
    torch.save(tiny_state("tiny-vit"), path)
    with pytest.raises(CheckpointError) as info:
        open_liv.create_model("tiny-rn", pretrained=path)
    message = str(info.value)
    assert "does not fit architecture 'tiny-rn'" in message
    assert "missing keys" in message and "unexpected keys" in message
    assert "looks like architecture 'tiny-vit'" in message
    assert str(path) in message


def test_partial_state_dict_lists_missing_keys(tmp_path):
    state = tiny_state()
    del state["logit_scale"]
    state["extra.weight"] = torch.zeros(1)
    path = tmp_path / "partial.pt"
    torch.save(state, path)
    with pytest.raises(CheckpointError, match=r"(?s)missing keys \(1\): logit_scale.*unexpected keys \(1\): "
                                              r"extra.weight.*ModifiedResNet image tower"):
        open_liv.create_model("tiny-rn", pretrained=path)


def test_shape_mismatch_is_reported(tmp_path):
    state = tiny_state()
    state["text_projection"] = torch.zeros(256, 128)
    path = tmp_path / "odd.pt"
    torch.save(state, path)
    with pytest.raises(CheckpointError, match=r"shape mismatches \(1\): text_projection \(file \(256, 128\)"):
        open_liv.create_model("tiny-rn", pretrained=path)


def test_truncated_files_are_named_truncated(tmp_path):
    full = tmp_path / "full.pt"
    torch.save(tiny_state(), full)
    data = full.read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"cut\.pt: truncated or corrupt"):
        weights.read_state_dict(cut)
    st = tmp_path / "full.safetensors"
    save_file(tiny_state(), str(st))
    cut_st = tmp_path / "cut.safetensors"
    cut_st.write_bytes(st.read_bytes()[:-1000])
    with pytest.raises(CheckpointError, match=r"cut\.safetensors: truncated or corrupt"):
        weights.read_state_dict(cut_st)


def test_not_a_checkpoint(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("these are not weights\n")
    with pytest.raises(CheckpointError, match="notes.txt: not a checkpoint"):
        weights.read_state_dict(text)
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(CheckpointError, match="empty file"):
        weights.read_state_dict(empty)
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        weights.read_state_dict(tmp_path / "missing.pt")
    nested = tmp_path / "nested.pt"
    torch.save({"epoch": 3, "config": {"lr": 1e-5}}, nested)
    with pytest.raises(CheckpointError, match="no state dict found"):
        weights.read_state_dict(nested)


def test_pickled_code_is_refused(tmp_path):
    path = tmp_path / "pickle.pt"
    torch.save({"liv": argparse.Namespace(lr=1e-5)}, path)  # any class: unpickling may run code
    with pytest.raises(CheckpointError, match="weights_only"):
        weights.read_state_dict(path)


def test_download_offline_fails_clearly_and_leaves_no_partial_file(tmp_path):
    dest = tmp_path / "cache" / "model.pt"
    with pytest.raises(CheckpointError, match="could not download .*offline"):
        weights.download("http://127.0.0.1:9/model.pt", dest, timeout=5)
    assert not dest.exists() and list(dest.parent.iterdir()) == []


def test_download_checks_sha256(tmp_path):
    src = tmp_path / "weights.bin"
    src.write_bytes(b"0123456789" * 1000)
    good = hashlib.sha256(src.read_bytes()).hexdigest()
    dest = weights.download(src.as_uri(), tmp_path / "cache" / "w.bin", sha256=good)
    assert dest.read_bytes() == src.read_bytes()
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        weights.download(src.as_uri(), tmp_path / "cache" / "bad.bin", sha256="0" * 64)
    assert not (tmp_path / "cache" / "bad.bin").exists()


def test_tags_resolve_into_the_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("OPEN_LIV_CACHE", str(tmp_path))
    cached = tmp_path / "liv" / "resnet50" / "model.pt"
    cached.parent.mkdir(parents=True)
    cached.write_bytes(b"x")
    assert weights.resolve_pretrained("RN50", "liv") == cached
    with pytest.raises(CheckpointError, match="RN50' only"):
        weights.resolve_pretrained("tiny-rn", "liv")
    url = weights._openai_url("RN50")
    assert url.endswith("/RN50.pt") and len(url.rsplit("/", 2)[-2]) == 64


def test_weights_of_another_input_size_say_to_load_the_runs_model_folder(tmp_path):
    torch.manual_seed(0)
    small = open_liv.create_model("tiny-rn", precision="fp32", image_size=64)
    torch.save(small.clip.state_dict(), tmp_path / "step.pt")
    with pytest.raises(CheckpointError, match=r"positional_embedding \(file \(5, 1024\), model \(10, 1024\)\)\n  only "
                                              r"the image tower's position embeddings differ: .* --model RUN/final"):
        open_liv.create_model("tiny-rn", pretrained=tmp_path / "step.pt")
    assert open_liv.create_model("tiny-rn", pretrained=tmp_path / "step.pt", image_size=64).image_size == 64
