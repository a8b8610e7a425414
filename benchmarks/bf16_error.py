"""Where bf16's reward error enters: a tiny-rn fitted to a video, its image tower run in fp32 with the
activations rounded to bf16 (and back) after one stage at a time, against fp32.

Videos: "flat" (tests/factories.py `video_frames`: one colour per frame, brightening, and a small block
sliding: the frames differ by a uniform shift), "textured" (`textured_video`: a smooth random scene the
camera pans across) and the real EPIC clip in ../shared when it is there. Rows: plain rounding after
each stage; the same rounding with a fixed dither of +-half a bf16 step added first (if the error is
the rounding of flat areas, all in one direction, dither removes it); and the real bf16 path (the
torch backend's folded bf16 tower, whichever kernels this CPU runs: oneDNN's on AMX / AVX512-BF16,
ATen's `_slow_conv2d_forward` under ONEDNN_MAX_CPU_ISA=AVX2, which leaves PyTorch no oneDNN bf16).

    python benchmarks/bf16_error.py
    ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2 python benchmarks/bf16_error.py
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import studylib
import torch

from open_liv.backends import fold_batchnorm
from open_liv.model import cpu_isa
from open_liv.reward import RewardModel

factories = studylib.factories()  # tests/factories.py

TEXT = "open microwave"
EPIC = Path(__file__).resolve().parents[2] / "shared" / "data" / "epic_open_microwave"
STAGES = ("input", "stem", "layer1", "layer2", "layer3", "layer4", "attnpool")


def rounded(x: torch.Tensor, dither: bool) -> torch.Tensor:
    if dither:  # the same pattern for every frame: no noise between frames, only decorrelated rounding
        u = torch.rand(x.shape[1:], generator=torch.Generator().manual_seed(1)) - 0.5
        x = x + u * torch.ldexp(torch.ones_like(x), torch.frexp(x)[1] - 8)
    return x.bfloat16().float()


def tower(visual, x: torch.Tensor, at: set[str], dither: bool) -> torch.Tensor:
    h = rounded(x, dither) if "input" in at else x
    h = visual.stem(h)
    h = rounded(h, dither) if "stem" in at else h
    for name in STAGES[2:6]:
        h = getattr(visual, name)(h)
        h = rounded(h, dither) if name in at else h
    z = visual.attnpool(h)
    return rounded(z, dither) if "attnpool" in at else z


def errors(values: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    r, r_ref = np.diff(values), np.diff(reference)
    return float(np.abs(values - reference).max()), float(np.abs(r - r_ref).max() / np.abs(r_ref).mean())


def main() -> None:
    videos = {"flat": factories.video_frames(57, 128, 224), "textured": factories.textured_video(57, 128, 224)}
    if EPIC.is_dir():
        from PIL import Image

        videos["EPIC"] = np.stack([np.asarray(Image.open(p).convert("RGB")) for p in sorted(EPIC.glob("*.jpg"))])
    print(f"# CPU ISA as the kernels see it: {cpu_isa()}; cells: max |dS|, max |dr| / mean |r| (tolerance "
          f"1e-2 and 0.1)")
    rows: dict[str, dict[str, tuple[float, float]]] = {}
    for name, frames in videos.items():
        model = factories.fit_to_video(frames, TEXT)
        model.precision, model.backend = "fp32", "torch"
        reference = RewardModel(model, text=TEXT).values(frames)
        with torch.no_grad():
            visual = fold_batchnorm(copy.deepcopy(model.clip.visual).eval())
            x, text = model.preprocess(frames), model.encode_text(TEXT)
            for dither in (False, True):
                for stage in (*STAGES, "all"):
                    at = set(STAGES) if stage == "all" else {stage}
                    label = f"{'dithered ' if dither else ''}rounding after {stage}"
                    rows.setdefault(label, {})[name] = errors(model.similarity(tower(visual, x, at, dither), text)
                                                              .numpy(), reference)
        model.precision = "bf16"
        rows.setdefault("the bf16 path (torch backend)", {})[name] = errors(
            RewardModel(model, text=TEXT).values(frames), reference)
    print("\n| rounding to bf16 | " + " | ".join(videos) + " |\n|---|" + "---|" * len(videos))
    for label, cells in rows.items():
        print(f"| {label} | " + " | ".join(f"{cells[v][0]:.4f}, {cells[v][1]:.3f}" for v in videos) + " |")


if __name__ == "__main__":
    main()
