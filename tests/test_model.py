"""The LIV model: preprocessing, encoders, similarity/value, fast path, save/load."""

import json

import numpy as np
import pytest
import torch
import torchvision.transforms as T

import open_liv
from open_liv import objectives
from open_liv.transforms import CLIP_MEAN, CLIP_STD, frames_to_tensor, preprocess_frames


def original_liv_transform(size):
    """What the original `LIV.forward` ran on [0,1] tensors (torchvision without antialias)."""
    return T.Compose([T.Resize(size, antialias=False), T.CenterCrop(size), T.Normalize(CLIP_MEAN, CLIP_STD)])


def test_list_models():
    assert open_liv.list_models()[:4] == ["RN50", "ViT-B-32", "tiny-rn", "tiny-vit"]


@pytest.mark.parametrize("arch,size,dim", [("tiny-rn", 112, 256), ("tiny-vit", 112, 256)])
def test_tiny_architectures_encode(arch, size, dim):
    model = open_liv.create_model(arch)
    assert model.image_size == size and model.embed_dim == dim and not model.training
    with torch.inference_mode():
        z = model.encode_image(torch.randint(0, 256, (2, 3, size, size), dtype=torch.uint8))
        t = model.encode_text(["open the drawer", "push the button"])
    assert z.shape == (2, dim) and t.shape == (2, dim)
    assert z.dtype == t.dtype == torch.float32


@pytest.mark.parametrize("hw", [(256, 456), (300, 200), (113, 113), (224, 224), (97, 150)])
def test_preprocessing_matches_original_torchvision_pipeline(hw):
    x = torch.rand(2, 3, *hw)
    got = preprocess_frames(x, 112)
    expected = original_liv_transform(112)(x)
    assert got.shape == (2, 3, 112, 112)
    torch.testing.assert_close(got, expected, atol=1e-6, rtol=0)


def test_preprocessing_uint8_hwc_equals_float_chw():
    rng = np.random.default_rng(0)
    hwc = rng.integers(0, 256, (3, 120, 160, 3), dtype=np.uint8)
    chw_float = torch.from_numpy(hwc).permute(0, 3, 1, 2).float() / 255
    a = preprocess_frames(hwc, 112)
    b = preprocess_frames(chw_float, 112)
    c = preprocess_frames(torch.from_numpy(hwc), 112)  # (B,H,W,3) uint8 tensor
    d = preprocess_frames(list(hwc), 112)  # list of frames
    for other in (b, c, d):
        torch.testing.assert_close(a, other, atol=1e-6, rtol=0)


def test_preprocessing_non_square_is_resized_by_shorter_side_then_centre_cropped():
    # a frame whose left and right thirds are black and middle white: the crop keeps the middle
    frame = np.zeros((100, 300, 3), dtype=np.uint8)
    frame[:, 100:200] = 255
    x = frames_to_tensor(frame)
    assert x.shape == (1, 3, 100, 300)
    out = preprocess_frames(frame, 50)
    raw = out * torch.tensor(CLIP_STD).view(1, 3, 1, 1) + torch.tensor(CLIP_MEAN).view(1, 3, 1, 1)
    assert out.shape == (1, 3, 50, 50)
    # the centre crop is the white middle third; a square stretch would show the black thirds
    assert raw[0, :, :, 1:-1].min() > 0.99


def test_preprocessing_rejects_bad_input():
    with pytest.raises(ValueError, match=r"\[0,1\]"):
        frames_to_tensor(torch.full((1, 3, 8, 8), 255.0))
    with pytest.raises(ValueError, match=r"\[0,1\]"):
        frames_to_tensor(torch.full((1, 3, 8, 8), -0.1))
    with pytest.raises(ValueError, match="NaN"):
        frames_to_tensor(torch.full((1, 3, 8, 8), float("nan")))
    with pytest.raises(TypeError, match="uint8"):
        frames_to_tensor(np.zeros((1, 8, 8, 3), dtype=np.float32))
    with pytest.raises(TypeError, match="uint8"):
        frames_to_tensor(torch.zeros((1, 3, 8, 8), dtype=torch.int16))
    with pytest.raises(ValueError, match="3 colour channels"):
        frames_to_tensor(torch.zeros((1, 4, 8, 8)))
    with pytest.raises(ValueError, match="shape"):
        frames_to_tensor(torch.zeros((8, 8)))
    with pytest.raises(ValueError, match="empty"):
        frames_to_tensor([])


def test_tokenizer_works_offline_and_rejects_empty_text(tiny_rn, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    tokens = tiny_rn.tokenize(["open microwave"])
    assert tokens.shape == (1, 77)
    # CLIP BPE: <start_of_text>=49406, "open"=1488, "microwave"=24240, <end_of_text>=49407
    assert tokens[0, :4].tolist() == [49406, 1488, 24240, 49407]
    with pytest.raises(ValueError, match="empty"):
        tiny_rn.encode_text(["open drawer", "  "])


def test_similarity_and_value(tiny_rn):
    a = torch.randn(5, 8)
    b = torch.randn(1, 8)
    s = tiny_rn.similarity(a, b)
    assert s.shape == (5,)
    expected = (a @ b.T).squeeze(1) / (a.norm(dim=1) * b.norm())
    torch.testing.assert_close(s, expected)
    torch.testing.assert_close(tiny_rn.value(a, b), expected / (1 - 0.98))
    assert tiny_rn.value(a, b, gamma=0.9)[0].item() == pytest.approx(expected[0].item() * 10, rel=1e-5)


def test_gradients_reach_both_towers():
    model = open_liv.create_model("tiny-rn", precision="fp32").train()
    frames = torch.randint(0, 256, (4 * 5, 3, 112, 112), dtype=torch.uint8)
    z = model.encode_image(frames).view(4, 5, -1)
    text = model.encode_text(["open drawer", "close drawer", "push", "open drawer"])
    loss = objectives.liv_loss(**dict(zip(("e0", "eg", "et", "et1", "etext"), z.unbind(1))), text_emb=text,
                                lang_weight=1.0).total
    loss.backward()
    image_grad = model.clip.visual.conv1.weight.grad
    text_grad = model.clip.transformer.resblocks[0].attn.in_proj_weight.grad
    assert image_grad is not None and image_grad.abs().sum() > 0
    assert text_grad is not None and text_grad.abs().sum() > 0


def test_default_fast_path_is_close_to_fp32():
    model = open_liv.create_model("tiny-rn", precision="fp32")
    frames = torch.randint(0, 256, (4, 3, 112, 112), dtype=torch.uint8)
    with torch.inference_mode():
        ref_image, ref_text = model.encode_image(frames), model.encode_text(["open drawer"])
        model.precision = "bf16"
        assert model.clip.visual.conv1.weight.is_contiguous(memory_format=torch.channels_last)
        image, text = model.encode_image(frames), model.encode_text(["open drawer"])
    assert image.dtype == torch.float32
    assert torch.nn.functional.cosine_similarity(image, ref_image).min() > 0.99
    assert torch.nn.functional.cosine_similarity(text, ref_text).min() > 0.99
    model.precision = "fp32"  # on a CPU fp32 keeps channels_last (faster oneDNN convolutions); elsewhere NCHW
    assert model.clip.visual.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    assert model.uses_channels_last() == (model.device.type == "cpu")
    with pytest.raises(ValueError, match="precision"):
        model.precision = "fp16-please"


@pytest.mark.parametrize("arch", ["tiny-rn", "tiny-vit"])
def test_save_pretrained_round_trip_is_bit_exact(arch, tmp_path):
    model = open_liv.create_model(arch, precision="fp32", gamma=0.95)
    with torch.no_grad():
        model.clip.logit_scale.fill_(3.0)
    model.save_pretrained(tmp_path / "m")
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["config.json", "model.safetensors"]
    config = json.loads((tmp_path / "m" / "config.json").read_text())
    assert config["arch"] == arch and config["gamma"] == 0.95
    loaded = open_liv.create_model(tmp_path / "m", precision="fp32")
    assert loaded.gamma == 0.95 and loaded.image_size == model.image_size
    a, b = model.clip.state_dict(), loaded.clip.state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    frames = torch.randint(0, 256, (2, 3, 112, 112), dtype=torch.uint8)
    with torch.inference_mode():
        assert torch.equal(model.encode_image(frames), loaded.encode_image(frames))
        assert torch.equal(model.encode_text(["push"]), loaded.encode_text(["push"]))


def test_save_pretrained_from_fast_path_loads_bit_exact(tmp_path):
    model = open_liv.create_model("tiny-rn", precision="bf16")  # channels_last weights
    model.save_pretrained(tmp_path / "m")
    loaded = open_liv.create_model(tmp_path / "m", precision="bf16")
    assert all(torch.equal(v, loaded.clip.state_dict()[k]) for k, v in model.clip.state_dict().items())


def test_create_model_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown architecture 'RN51'"):
        open_liv.create_model("RN51")
    (tmp_path / "weights.pt").write_bytes(b"x")
    with pytest.raises(ValueError, match="not a model directory"):
        open_liv.create_model(tmp_path / "weights.pt")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text('{"format": "something-else"}')
    with pytest.raises(ValueError, match="not an open-liv model config"):
        open_liv.create_model(bad)


def test_fast_inference_tower_tracks_weight_updates():
    """Inference folds BatchNorm into a bf16 copy of the tower; it must follow every weight change."""
    model = open_liv.create_model("tiny-rn", precision="bf16")
    frames = torch.randint(0, 256, (3, 3, 112, 112), dtype=torch.uint8)

    def unfolded():  # autograd on: the module itself runs, under autocast
        with torch.enable_grad():
            return model.encode_image(frames).detach()

    with torch.inference_mode():
        folded = model.encode_image(frames)
    assert model.inference_engine is not None
    assert torch.nn.functional.cosine_similarity(folded, unfolded()).min() > 0.999
    with torch.no_grad():
        model.clip.visual.attnpool.c_proj.weight.mul_(-1.0)
        model.clip.visual.bn1.running_var.mul_(4.0)
    with torch.inference_mode():
        after = model.encode_image(frames)
    assert torch.nn.functional.cosine_similarity(after, folded).max() < 0
    assert torch.nn.functional.cosine_similarity(after, unfolded()).min() > 0.999
    model.train()
    with torch.no_grad():
        assert model.encode_image(frames).shape == (3, 256)  # training mode: batch statistics, no folding


def test_texts_past_the_context_warn_once_or_are_refused(tiny_rn, caplog):
    long = "open the drawer " * 30  # 90 words: past CLIP's 77 tokens
    with caplog.at_level("WARNING"):
        a = tiny_rn.encode_text([long, long])
        tiny_rn.encode_text([long])
    warnings = [r for r in caplog.records if "tokens" in r.getMessage()]
    assert len(warnings) == 1 and "has 92 tokens; the model reads only the first 77" in warnings[0].getMessage()
    assert torch.equal(a[0], a[1])
    strict = open_liv.create_model("tiny-rn", precision="fp32")
    strict.strict_text = True
    with pytest.raises(ValueError, match="92 tokens"):
        strict.encode_text([long])
    strict.encode_text(["open the drawer"])  # short texts are fine


def test_model_files_follow_the_umask(tiny_rn, tmp_path):
    import os
    import stat

    old = os.umask(0o022)
    try:
        tiny_rn.save_pretrained(tmp_path / "m")
    finally:
        os.umask(old)
    for name in ("model.safetensors", "config.json"):
        assert stat.S_IMODE((tmp_path / "m" / name).stat().st_mode) == 0o644, name


def test_a_bad_model_config_names_the_file_and_the_fix(tiny_rn, tmp_path):
    import json

    tiny_rn.save_pretrained(tmp_path / "m")
    config = json.loads((tmp_path / "m" / "config.json").read_text())
    (tmp_path / "m" / "config.json").write_text(json.dumps({k: v for k, v in config.items() if k != "open_clip"}))
    with pytest.raises(ValueError, match=r"m/config.json: needs `arch` and an `open_clip` block"):
        open_liv.create_model(tmp_path / "m")
    (tmp_path / "m" / "config.json").write_text(json.dumps({**config, "gamma": 1.0}))
    with pytest.raises(ValueError, match=r"m/config.json: gamma must be a number in \[0, 1\)"):
        open_liv.create_model(tmp_path / "m")
