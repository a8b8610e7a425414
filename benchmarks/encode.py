"""Image-encoding throughput: fp32 eager (the original's CPU path) vs open-liv's default path.

Both paths run in this process on the same weights and the same frames (uint8, already at the
model's input size, so preprocessing is a cast and a normalisation). The default path is bf16
autocast + channels_last where the CPU runs bf16 fast (AMX / AVX512-BF16), else fp32; for inference
of conv towers it also folds BatchNorm into the convolutions. The two paths alternate, and the
medians are reported, so that drift on a shared machine hits both.
Also reports how close the fast embeddings are to fp32 (cosine similarity, per frame).

    python benchmarks/encode.py                      # RN50 @224 and tiny-rn @112
    python benchmarks/encode.py --arch RN50 --batch 32 --seconds 20
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch

import open_liv
from open_liv.model import fast_dtype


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arch", nargs="+", default=["RN50", "tiny-rn"])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--seconds", type=float, default=30.0, help="timed seconds per path and arch")
    parser.add_argument("--rounds", type=int, default=3, help="alternations of the two paths")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    machine = (f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, torch "
               f"{torch.__version__}, fast dtype {fast_dtype(torch.device('cpu'))}")
    print(f"# encode benchmark on {machine}")
    results = [bench(a, args.batch, args.seconds, args.rounds) for a in args.arch]
    if args.json:
        print(json.dumps(results, indent=2))
        return
    print(f"{'arch':<9} {'px':>4} {'batch':>5} {'fp32 eager f/s':>15} {'default f/s':>12} {'ratio':>6} "
          f"{'min cos':>8}  default path")
    for r in results:
        print(f"{r['arch']:<9} {r['image_size']:>4} {r['batch']:>5} {r['fp32_eager_frames_per_s']:>15} "
              f"{r['default_frames_per_s']:>12} {r['speedup']:>5}x {r['cosine_to_fp32_min']:>8}  {r['fast_path']}")


if __name__ == "__main__":
    main()
