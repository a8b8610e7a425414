"""Image-encoding throughput of every inference backend against fp32 eager, and their numeric error.

Paths, all in this process on the same weights and the same frames (uint8, already at the model's
input size, so preprocessing is a cast and a normalisation):
  fp32 eager   precision fp32, backend torch (the original's CPU path: the baseline)
  torch        precision auto, backend torch (bf16 folded conv tower, channels_last: the earlier default)
  compile      precision auto, backend compile (torch.compile, inductor weight freezing)
  openvino     precision auto, backend openvino (bf16 where the CPU has AMX / AVX512-BF16)
For each architecture and batch the paths alternate `--rounds` times, so drift on a shared machine
hits all of them; medians are reported. Each path runs in a process of its own: with all four runtimes
loaded in one process, RN50 at batch 1 ran 2.4x slower on torch. First call: the first encode of a
fresh engine in the first round, compile or conversion included (OpenVINO's on-disk cache starts empty;
inductor's own on-disk cache is left as it is, so its first call is shorter once a graph was built).

Error: values S(frame, text) and rewards S(t+1) - S(t) of each path against fp32 eager on the real
EPIC clip, with models whose values rise along it: tiny-rn fitted end to end (`tests/factories.py`
fit_to_video), RN50 with its attention-pool head and text tower fitted on frozen random features.

Every row also gives GFLOP/s (frames/s x the tower's GFLOP per frame, counted by torch's flop counter)
and its share of the machine's nominal-clock peak for the numerics that path ran (fp32, or bf16 where the
CPU runs it natively); `benchmarks/studylib.py` says how the peak is computed. That peak takes the clock
from /proc/cpuinfo, which in a VM is the nominal clock (an EPYC VM says 2.45 GHz): cores that boost above
it can pass "100 %", which is then no share of anything. Such a row says "clock above nominal" and gives
the ratio to the nominal-clock peak, not a percentage; the clock is not measured.

    python benchmarks/encode.py                                  # the table in RESULTS.md
    python benchmarks/encode.py --arch tiny-rn --batch 16 --seconds 2 --paths fp32 openvino
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import studylib
import torch
from studylib import clock_ghz, count_gflop, describe, peak_gflops

import open_liv

SHARED_FRAMES = Path(__file__).resolve().parents[2] / "shared" / "data" / "epic_open_microwave"
PATHS = studylib.INFERENCE_PATHS  # path -> (precision, backend)


def of_nominal_peak(gflops: float, dtype: str) -> str:
    """`gflops` as a share of the nominal-clock peak of `dtype`'s path ("?" where the peak is unknown). Above
    the peak the cores ran faster than the nominal clock: flagged, with the ratio, never as "112 %"."""
    peak = peak_gflops(dtype)
    if not peak:
        return "?"
    if gflops > peak:
        return f"clock above nominal ({gflops / peak:.2f}x the nominal-clock peak)"
    return f"{100 * gflops / peak:.1f} %"


def peak_line() -> str:
    """How the peak the shares are of is made, with the clock it assumes."""
    ghz = clock_ghz()
    clock = f"{ghz:.2f} GHz" if ghz else "? GHz"
    return (f"share of the nominal-clock peak (threads x {clock}, the /proc/cpuinfo clock, x FLOP per cycle of "
            f"the numerics); cores can run above that clock, and a path that passes the peak says "
            f"'clock above nominal' instead of a share")


def timed(model, frames, seconds: float) -> float:
    """Frames per second of `model.encode_image` over at least `seconds` (at least one call)."""
    done, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds or done == 0:
        model.encode_image(frames)
        done += len(frames)
    return done / (time.perf_counter() - start)


def measure(arch: str, batch: int, path: str, seconds: float) -> dict:
    """One path alone in this process: first call (engine built from scratch) and frames/s."""
    torch.manual_seed(0)
    model = open_liv.create_model(arch, precision=PATHS[path][0], backend=PATHS[path][1])
    frames = torch.randint(0, 256, (batch, 3, model.image_size, model.image_size), dtype=torch.uint8)
    with torch.inference_mode():
        start = time.perf_counter()
        model.encode_image(frames)
        first = time.perf_counter() - start
        model.encode_image(frames)  # warm-up
        dtype = "bf16" if getattr(model.inference_engine(), "dtype", None) == torch.bfloat16 else "fp32"
        fps = timed(model, frames, seconds)
    gflop = count_gflop(model.clip.visual, model.preprocess(frames[:1]).requires_grad_(False))
    return {"first_call_s": round(first, 2), "frames_per_s": fps, "image_size": model.image_size,
            "gflop_per_frame": gflop, "dtype": dtype}


def bench(arch: str, batches: list[int], paths: list[str], seconds: float, rounds: int) -> list[dict]:
    """Each path in a process of its own (runtimes loaded side by side slow each other: RESULTS.md),
    the processes alternating `rounds` times; medians, and the first round's first call."""
    import subprocess

    rows = []
    for batch in batches:
        runs: dict[str, list[dict]] = {path: [] for path in paths}
        for _ in range(rounds):
            for path in paths:
                out = subprocess.run([sys.executable, __file__, "--worker", arch, str(batch), path, str(seconds)],
                                     check=True, capture_output=True, text=True).stdout
                runs[path].append(json.loads(out.strip().splitlines()[-1]))
        fp32 = statistics.median(r["frames_per_s"] for r in runs["fp32"]) if "fp32" in runs else None
        for path in paths:
            fps = statistics.median(r["frames_per_s"] for r in runs[path])
            gflops = fps * runs[path][0]["gflop_per_frame"]
            rows.append({"arch": arch, "image_size": runs[path][0]["image_size"], "batch": batch, "path": path,
                         "frames_per_s": round(fps, 1), "vs_fp32": round(fps / fp32, 2) if fp32 else None,
                         "first_call_s": runs[path][0]["first_call_s"], "dtype": runs[path][0]["dtype"],
                         "gflops": round(gflops, 1),
                         "of_nominal_peak": of_nominal_peak(gflops, runs[path][0]["dtype"])})
            print(json.dumps(rows[-1]), flush=True)
    return rows


def fitted(arch: str, frames: np.ndarray, text: str):
    """A model whose values rise along `frames` (see the module docstring)."""
    if arch == "tiny-rn":
        return studylib.factories().fit_to_video(frames, text)
    torch.manual_seed(0)
    model = open_liv.create_model(arch, precision="fp32", backend="torch")
    visual = model.clip.visual
    x = model.preprocess(frames[::3])
    # at init BatchNorm's running statistics (0, 1) do not normalise, and every frame's features come out
    # alike; set them to the clip's own statistics first
    for bn in (m for m in visual.modules() if isinstance(m, torch.nn.BatchNorm2d)):
        bn.reset_running_stats()
        bn.momentum = None  # a cumulative average: one pass sets the batch statistics
    visual.train()
    with torch.no_grad():
        visual(x)
    visual.eval()
    with torch.no_grad():
        features = visual.layer4(visual.layer3(visual.layer2(visual.layer1(visual.stem(x)))))
    target = torch.linspace(-0.5, 0.5, len(frames))[::3]
    tokens = model.tokenize([text])
    params = list(visual.attnpool.parameters()) + [model.clip.text_projection]
    optimiser = torch.optim.Adam(params, lr=1e-3)
    visual.attnpool.train()
    for _ in range(60):
        values = model.similarity(visual.attnpool(features), model.encode_text(tokens))
        loss = torch.nn.functional.mse_loss(values, target)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return model.eval()


def reward_error(arch: str, paths: list[str], frames_dir: Path, text: str) -> list[dict]:
    """Each path's values and rewards against fp32 eager on the real clip, for a fitted model."""
    from PIL import Image

    from open_liv.reward import RewardModel

    files = sorted(p for p in frames_dir.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    video = np.stack([np.asarray(Image.open(p).convert("RGB")) for p in files])
    model = fitted(arch, video, text)
    values = {}
    for path in paths:
        model.precision, model.backend = PATHS[path]
        values[path] = RewardModel(model, text=text, batch_size=len(video)).values(video)
    ref = values["fp32"]
    rows = []
    for path in paths:
        r, r_ref = np.diff(values[path]), np.diff(ref)
        rows.append({"arch": arch, "path": path, "frames": len(video),
                     "value_range_fp32": round(float(ref.max() - ref.min()), 3),
                     "max_abs_value_error": round(float(np.abs(values[path] - ref).max()), 5),
                     "mean_abs_reward_fp32": round(float(np.abs(r_ref).mean()), 5),
                     "max_reward_error_over_mean_reward": round(float(np.abs(r - r_ref).max() / np.abs(r_ref).mean()),
                                                                3)})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arch", nargs="+", default=["RN50", "tiny-rn"])
    parser.add_argument("--batch", nargs="+", type=int, default=[1, 16, 64])
    parser.add_argument("--paths", nargs="+", default=list(PATHS), choices=list(PATHS))
    parser.add_argument("--seconds", type=float, default=6.0, help="timed seconds per path, arch and batch")
    parser.add_argument("--rounds", type=int, default=3, help="alternations of the paths")
    parser.add_argument("--frames", type=Path, default=SHARED_FRAMES, help="real video for the error")
    parser.add_argument("--text", default="open microwave")
    parser.add_argument("--no-error", action="store_true", help="skip the error measurement")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    parser.add_argument("--worker", nargs=4, metavar=("ARCH", "BATCH", "PATH", "SECONDS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        arch, batch, path, seconds = args.worker
        print(json.dumps(measure(arch, int(batch), path, float(seconds))))
        return
    machine = describe()
    print(f"# encode benchmark on {machine}")
    cache = tempfile.mkdtemp(prefix="open-liv-bench-cache.")
    os.environ["OPEN_LIV_CACHE"] = cache  # OpenVINO conversions start cold and never touch the user's cache
    try:
        throughput = [row for arch in args.arch for row in bench(arch, args.batch, args.paths, args.seconds,
                                                                 args.rounds)]
        errors = [] if args.no_error or not args.frames.is_dir() else [
            row for arch in args.arch for row in reward_error(arch, ["fp32", *[p for p in args.paths if p != "fp32"]],
                                                              args.frames, args.text)]
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "peak": peak_line(), "throughput": throughput,
                                         "error": errors}, indent=2))
    print(f"\n| arch | px | batch | {' | '.join(args.paths)} |\n|---|---|---|" + "---|" * len(args.paths))
    for arch in args.arch:
        for batch in args.batch:
            cells = {r["path"]: r for r in throughput if r["arch"] == arch and r["batch"] == batch}
            size = next(iter(cells.values()))["image_size"]
            print(f"| {arch} | {size} | {batch} | " + " | ".join(
                f"{cells[p]['frames_per_s']}" + (f" ({cells[p]['vs_fp32']}x)" if cells[p]["vs_fp32"] else "")
                for p in args.paths) + " |")
    print(f"\nGFLOP/s and {peak_line()}:")
    print(f"| arch | batch | {' | '.join(args.paths)} |\n|---|---|" + "---|" * len(args.paths))
    for arch in args.arch:
        for batch in args.batch:
            cells = {r["path"]: r for r in throughput if r["arch"] == arch and r["batch"] == batch}
            print(f"| {arch} | {batch} | " + " | ".join(
                f"{cells[p]['gflops']} ({cells[p]['dtype']}, {cells[p]['of_nominal_peak']})" for p in args.paths)
                + " |")
    print("\nfirst call (s): " + "; ".join(f"{r['arch']} b{r['batch']} {r['path']} {r['first_call_s']}"
                                           for r in throughput if r["path"] != "fp32"))
    if errors:
        print("\n| arch | path | S range (fp32) | max abs S error | mean abs r (fp32) | max abs r error / mean abs r |")
        print("|---|---|---|---|---|---|")
        for e in errors:
            print(f"| {e['arch']} | {e['path']} | {e['value_range_fp32']} | {e['max_abs_value_error']} | "
                  f"{e['mean_abs_reward_fp32']} | {e['max_reward_error_over_mean_reward']} |")


if __name__ == "__main__":
    main()
