"""Training throughput: LIV samples per second (five frames each), fp32 eager vs the default path.

One training step = encode B x 5 frames and B texts, the LIV loss (InfoNCE + VIP image goal + VIP
text goal, 3 negatives), backward, Adam step: what `liv train` does per step, minus data loading
(measured separately by benchmarks/data.py). Both paths run in this process on the same weights,
alternating; the peak resident memory of each path is sampled while it runs. A third path, "flash",
is the default path with PyTorch's own choice of attention kernel (flash attention on CPU), which
`LIVModel` replaces by the math kernel under autograd on CPU. The fp32 baseline is the original's eager
path in NCHW; the default's fp32 (on a CPU without native bf16) runs the conv tower channels_last. Each
row also gives GFLOP/s (the step's FLOPs counted by torch's flop counter) and their share of the
machine's peak for the numerics that ran (`benchmarks/studylib.py`).

    python benchmarks/train.py                       # RN50 @224 (batch 4) and tiny-rn @112 (batch 16)
    python benchmarks/train.py --arch tiny-rn --batch 32 --steps 10
"""

from __future__ import annotations

import argparse
import os
import statistics
import threading
import time

import torch
from studylib import count_gflop, describe, machine_fraction

import open_liv
from open_liv import objectives

TEXTS = ["open the drawer", "close the drawer", "push the button", "open the window"]


class PeakRSS:
    """Peak resident set size (MiB) of this process while the block runs."""

    def __enter__(self):
        self.peak, self._stop = 0.0, threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()
        return self

    def _watch(self):
        page = os.sysconf("SC_PAGE_SIZE")
        while not self._stop.is_set():
            with open("/proc/self/statm") as f:
                self.peak = max(self.peak, int(f.read().split()[1]) * page / 2**20)
            time.sleep(0.02)

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def step(model, optimizer, frames, texts, generator):
    b = frames.shape[0]
    z = model.encode_image(frames.flatten(0, 1)).view(b, 5, -1)
    terms = objectives.liv_loss(**dict(zip(("e0", "eg", "et", "et1", "etext"), z.unbind(1))),
                                text_emb=model.encode_text(texts), lang_weight=1.0, num_negatives=3,
                                generator=generator)
    optimizer.zero_grad(set_to_none=True)
    terms.total.backward()
    optimizer.step()


def bench(arch: str, batch: int, steps: int, rounds: int) -> dict:
    torch.manual_seed(0)
    model = open_liv.create_model(arch, precision="fp32").train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-5, betas=(0.9, 0.98), eps=1e-6, weight_decay=1e-3)
    size = model.image_size
    frames = torch.randint(0, 256, (batch, 5, 3, size, size), dtype=torch.uint8)
    texts = [TEXTS[i % len(TEXTS)] for i in range(batch)]
    generator = torch.Generator().manual_seed(0)
    speeds = {"fp32": [], "auto": [], "flash": []}
    peaks = {"fp32": 0.0, "auto": 0.0, "flash": 0.0}
    ours, channels_last = model.tower_context, model.uses_channels_last

    def use(path: str) -> None:
        # fp32: the original's eager path, NCHW (the default's fp32 on a CPU is channels_last)
        model.uses_channels_last = (lambda: False) if path == "fp32" else channels_last
        model.precision = "fp32" if path == "fp32" else "auto"  # (setting it lays the conv tower out anew)
        model.tower_context = model.autocast if path == "flash" else ours  # flash: autocast only

    for path in speeds:  # warm-up
        use(path)
        step(model, optimizer, frames, texts, generator)
    for _ in range(rounds):
        for precision in speeds:
            use(precision)
            with PeakRSS() as rss:
                start = time.perf_counter()
                for _ in range(steps):
                    step(model, optimizer, frames, texts, generator)
                speeds[precision].append(steps * batch / (time.perf_counter() - start))
            peaks[precision] = max(peaks[precision], rss.peak)
    fp32, fast = statistics.median(speeds["fp32"]), statistics.median(speeds["auto"])
    use("auto")
    gflop = count_gflop(step, model, optimizer, frames, texts, generator)  # forward and backward of one step
    dtype = "bf16" if model.autocast_dtype() == torch.bfloat16 else "fp32"
    return {"arch": arch, "px": size, "batch": batch, "fp32": fp32, "fast": fast, "ratio": fast / fp32,
            "flash": statistics.median(speeds["flash"]), "gflop_per_step": gflop,
            "gflops_fp32": fp32 / batch * gflop, "gflops_fast": fast / batch * gflop, "dtype": dtype,
            "rss_fp32": peaks["fp32"], "rss_fast": peaks["auto"], "path": str(model.autocast_dtype())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arch", nargs="+", default=["RN50", "tiny-rn"])
    parser.add_argument("--batch", type=int, nargs="+", default=None, help="per arch (default RN50 4, else 16)")
    parser.add_argument("--steps", type=int, default=3, help="timed steps per path and round")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    batches = args.batch or [4 if a == "RN50" else 16 for a in args.arch]
    print(f"# train benchmark on {describe()}")
    print(f"{'arch':<8} {'px':>4} {'batch':>5} {'fp32 samples/s':>15} {'default samples/s':>18} {'ratio':>6} "
          f"{'peak RSS fp32':>14} {'peak RSS default':>17} {'default, flash attn':>20}  GFLOP/s (share of peak)")
    for arch, batch in zip(args.arch, batches):
        r = bench(arch, batch, args.steps, args.rounds)
        print(f"{r['arch']:<8} {r['px']:>4} {r['batch']:>5} {r['fp32']:>15.2f} {r['fast']:>18.2f} {r['ratio']:>5.2f}x "
              f"{r['rss_fp32']:>11.0f} MiB {r['rss_fast']:>14.0f} MiB {r['flash']:>20.2f}  "
              f"fp32 {r['gflops_fp32']:.0f} ({machine_fraction(r['gflops_fp32'], 'fp32')}), default "
              f"{r['gflops_fast']:.0f} ({r['dtype']}, {machine_fraction(r['gflops_fast'], r['dtype'])}); "
              f"{r['gflop_per_step']:.1f} GFLOP per step")


if __name__ == "__main__":
    main()
