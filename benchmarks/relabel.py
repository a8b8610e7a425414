"""`relabel_dataset` end to end (decode + encode + parquet), and where its time goes.

For each dataset and backend: the whole relabelling (frames/s over all frames), then its two halves
alone, in the same process: decoding every chunk (`read_frames`, as relabel reads them) and encoding
the same frames already in memory (`encode_frames`, a group of chunks at a time, as relabel encodes
them; timed on a second pass). Run one backend per process: runtimes loaded side by side slow each other.
The halves do not add up to the whole exactly: decoding runs on the same two cores as encoding.

    python benchmarks/relabel.py --data runs/study/data/train --backends torch             # tiny-rn, 112 px
    python benchmarks/relabel.py --data runs/study/data/train --backends openvino
    liv demos metaworld --out runs/lerobot224 --tasks button-press drawer-open --episodes 10 --size 224
    python benchmarks/relabel.py --data runs/lerobot224 --arch RN50 --backends openvino    # RN50, 224 px
    python benchmarks/relabel.py --data runs/study/data/train --memory [--max-frames 1800]  # peak memory

`--memory` runs the relabelling alone and samples resident anonymous memory every 50 ms: its peak above the
level once the model is built should not grow with the dataset (frames stream in chunks).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import open_liv
from open_liv.data import open_dataset
from open_liv.relabelling import DatasetSource, batch_groups, chunk_episodes, output_parts, relabel_dataset
from open_liv.reward import encode_frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--arch", default="tiny-rn")
    parser.add_argument("--backends", nargs="+", default=["openvino"])
    parser.add_argument("--max-frames", type=int, default=None, help="use the first episodes up to this many frames")
    parser.add_argument("--memory", action="store_true", help="only the relabelling, with its peak resident memory")
    args = parser.parse_args()
    if args.memory and args.data.suffix == ".npz":
        return peak_memory(args.data, args)
    dataset = open_dataset(args.data)
    if args.max_frames:
        total, keep = 0, []
        for ep in dataset.episodes:
            if total >= args.max_frames:
                break
            keep.append(ep)
            total += ep.length
        dataset.episodes = keep
    frames_total = sum(ep.length for ep in dataset.episodes)
    first = dataset.read_frames(dataset.episodes[0].index, [0])[0]
    print(f"# relabel benchmark: {args.data} ({len(dataset)} episodes, {frames_total} frames, {first.shape[1]}x"
          f"{first.shape[0]}), {args.arch}, {torch.get_num_threads()} threads")
    if args.memory:
        return peak_memory(dataset, args)
    source = DatasetSource(dataset)
    groups = [g for part in output_parts(chunk_episodes(source.lengths)) for g in batch_groups(part)]
    start = time.perf_counter()
    decoded = [np.concatenate([source.frames(c.episode, c.start, c.stop) for c in g]) for g in groups]
    decode_s = time.perf_counter() - start
    read = sum(len(d) for d in decoded)
    print(f"decode only: {read} frames read in {decode_s:.1f} s ({read / decode_s:.0f} frames/s)")
    torch.manual_seed(0)
    for backend in args.backends:
        model = open_liv.create_model(args.arch, backend=backend)
        with torch.inference_mode():
            start = time.perf_counter()
            model.encode_image(decoded[0][:64])  # the engine is built here (conversion, compile)
            build_s = time.perf_counter() - start
            for _ in range(2):  # the second pass is timed: the first also warms the allocator
                start = time.perf_counter()
                for frames in decoded:
                    encode_frames(model, frames)
                encode_s = time.perf_counter() - start
        with tempfile.TemporaryDirectory() as tmp:
            result = relabel_dataset(model, dataset, Path(tmp) / "r.parquet", text_from_task=True, progress=False)
        whole = result["seconds"]
        print(f"{backend:<9} end to end {frames_total / whole:6.0f} frames/s ({whole:.1f} s); encode only "
              f"{read / encode_s:6.0f} frames/s ({encode_s:.1f} s); engine built in {build_s:.1f} s; decode "
              f"{decode_s / whole:.0%} and encode {encode_s / whole:.0%} of the end-to-end time")
        del model


def anon_mib() -> float:
    """Resident anonymous memory: a memory-mapped buffer's file pages are page cache, not the process's."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("RssAnon:")) / 1024


def peak_memory(source, args) -> None:
    """The relabelling alone (`source`: a dataset or a replay-buffer .npz) and its peak anonymous memory."""
    import threading

    model = open_liv.create_model(args.arch, backend=args.backends[0])
    with torch.inference_mode():  # build the engine before the baseline
        model.encode_image(torch.zeros((8, 3, model.image_size, model.image_size), dtype=torch.uint8))
    rss_mib = anon_mib
    base, peak, done = rss_mib(), [0.0], threading.Event()

    def sample():
        while not done.wait(0.05):
            peak[0] = max(peak[0], rss_mib())

    thread = threading.Thread(target=sample)
    thread.start()
    with tempfile.TemporaryDirectory() as tmp:
        result = relabel_dataset(model, source, Path(tmp) / "r.parquet", text_from_task=True, progress=False)
    done.set()
    thread.join()
    print(f"{args.backends[0]}: {result['frames']} frames in {result['seconds']:.1f} s; resident memory {base:.0f} MiB "
          f"with the model built, peak {peak[0]:.0f} MiB during the relabelling ({peak[0] - base:+.0f} MiB; "
          "anonymous memory)")


if __name__ == "__main__":
    main()
