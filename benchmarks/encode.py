"""Image-encoding throughput: fp32 eager (the original's CPU path) vs open-liv's default path.

Both paths run in this process on the same weights and the same frames (uint8, already at the
model's input size, so preprocessing is a cast and a normalisation). The default path is bf16
autocast + channels_last where the CPU runs bf16 fast (AMX / AVX512-BF16), else fp32; for inference
of conv towers it also folds BatchNorm into the convolutions. The two paths alternate, and the
medians are reported, so that drift on a shared machine hits both.
Also reports how close the fast embeddings are to fp32: the per-frame cosine similarity, and, with
`--model`, the error of values S(frame, text) and of rewards S(t+1) - S(t) on a real video.

    python benchmarks/encode.py                      # RN50 @224 and tiny-rn @112
    python benchmarks/encode.py --arch RN50 --batch 32 --seconds 20
    python benchmarks/encode.py --arch tiny-rn --model runs/demo/model   # value error, trained model
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

import open_liv
from open_liv.model import fast_dtype

SHARED_FRAMES = Path(__file__).resolve().parents[2] / "shared" / "data" / "epic_open_microwave"


def timed(model, frames, seconds: float) -> float:
    """Frames per second of `model.encode_image` over at least `seconds`."""
    done, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds or done == 0:
        model.encode_image(frames)
        done += len(frames)
    return done / (time.perf_counter() - start)


def bench(arch: str, batch: int, seconds: float, rounds: int) -> dict:
    """Alternate fp32 eager and the default path `rounds` times (so drift hits both); medians."""
    torch.manual_seed(0)
    model = open_liv.create_model(arch, precision="fp32")
    size = model.image_size
    frames = torch.randint(0, 256, (batch, 3, size, size), dtype=torch.uint8)
    speeds: dict[str, list[float]] = {"fp32": [], "auto": []}
    with torch.inference_mode():
        for precision in speeds:  # warm-up: first calls allocate and pick kernels
            model.precision = precision
            model.encode_image(frames)
            model.encode_image(frames)
        for _ in range(rounds):
            for precision in speeds:
                model.precision = precision
                speeds[precision].append(timed(model, frames, seconds / rounds))
        model.precision = "fp32"
        ref = model.encode_image(frames)
        model.precision = "auto"
        out = model.encode_image(frames)
    cos = torch.nn.functional.cosine_similarity(ref, out, dim=-1)
    fp32, fast = statistics.median(speeds["fp32"]), statistics.median(speeds["auto"])
    return {
        "arch": arch, "image_size": size, "batch": batch,
        "fast_path": str(model.autocast_dtype()).replace("torch.", "") + (
            " + channels_last + BN folded" if model._uses_channels_last() else ""),
        "fp32_eager_frames_per_s": round(fp32, 1), "default_frames_per_s": round(fast, 1),
        "speedup": round(fast / fp32, 2),
        "cosine_to_fp32_min": round(float(cos.min()), 5), "cosine_to_fp32_mean": round(float(cos.mean()), 5),
    }


def reward_error(source: str, frames_dir: Path, text: str) -> dict:
    """How far the default path's values and rewards are from fp32 on a real video.

    Random weights map all frames of a video to nearly one embedding, which hides errors; pass a
    trained model directory (e.g. the one `make demo` writes) as `source` for a meaningful figure.
    """
    from PIL import Image

    paths = sorted(p for p in frames_dir.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    video = np.stack([np.asarray(Image.open(p).convert("RGB")) for p in paths])
    model = open_liv.create_model(source, precision="fp32")
    values = {}
    with torch.inference_mode():
        for precision in ("fp32", "auto"):
            model.precision = precision
            values[precision] = model.similarity(model.encode_image(video), model.encode_text([text]))
    ref, fast = values["fp32"], values["auto"]
    reward_ref, reward_fast = ref.diff(), fast.diff()
    return {"model": source, "frames": len(video), "value_range_fp32": round(float(ref.max() - ref.min()), 4),
            "max_abs_value_error": round(float((fast - ref).abs().max()), 5),
            "mean_abs_reward_fp32": round(float(reward_ref.abs().mean()), 5),
            "max_abs_reward_error": round(float((reward_fast - reward_ref).abs().max()), 5)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arch", nargs="+", default=["RN50", "tiny-rn"])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--seconds", type=float, default=30.0, help="timed seconds per path and arch")
    parser.add_argument("--rounds", type=int, default=3, help="alternations of the two paths")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--frames", type=Path, default=SHARED_FRAMES, help="real video for the value error")
    parser.add_argument("--text", default="open microwave")
    parser.add_argument("--model", nargs="*", default=[], help="model dirs or archs for the value error")
    args = parser.parse_args()
    machine = (f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, torch "
               f"{torch.__version__}, fast dtype {fast_dtype(torch.device('cpu'))}")
    print(f"# encode benchmark on {machine}")
    results = [bench(a, args.batch, args.seconds, args.rounds) for a in args.arch]
    errors = [reward_error(m, args.frames, args.text) for m in args.model] if args.frames.is_dir() else []
    if args.json:
        print(json.dumps({"throughput": results, "value_error": errors}, indent=2))
        return
    print(f"{'arch':<9} {'px':>4} {'batch':>5} {'fp32 eager f/s':>15} {'default f/s':>12} {'ratio':>6} "
          f"{'min cos':>8}  default path")
    for r in results:
        print(f"{r['arch']:<9} {r['image_size']:>4} {r['batch']:>5} {r['fp32_eager_frames_per_s']:>15} "
              f"{r['default_frames_per_s']:>12} {r['speedup']:>5}x {r['cosine_to_fp32_min']:>8}  {r['fast_path']}")
    if errors:
        print(f"\nvalues S(frame, {args.text!r}) on {args.frames.name}: default path vs fp32")
        print(f"{'model':<28} {'S range':>8} {'max |dS|':>9} {'mean |r|':>9} {'max |dr|':>9}")
    for e in errors:
        print(f"{e['model'][-28:]:<28} {e['value_range_fp32']:>8} {e['max_abs_value_error']:>9} "
              f"{e['mean_abs_reward_fp32']:>9} {e['max_abs_reward_error']:>9}")


if __name__ == "__main__":
    main()
