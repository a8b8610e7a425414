"""`relabel_dataset` end to end (decode + encode + parquet), and where its time goes.

For each dataset and backend: the whole relabelling (frames/s over all frames), then its two halves
alone, in the same process: decoding every chunk (`read_frames`, as relabel reads them) and encoding
the same frames already in memory (`encode_frames`, a chunk at a time, as relabel encodes them; timed on
a second pass). Run one backend per process: runtimes loaded side by side slow each other.
The halves do not add up to the whole exactly: decoding runs on the same two cores as encoding.

    python benchmarks/relabel.py --data runs/study/data/train --backends torch             # tiny-rn, 112 px
    python benchmarks/relabel.py --data runs/study/data/train --backends openvino
    liv demos metaworld --out runs/lerobot224 --tasks button-press drawer-open --episodes 10 --size 224
    python benchmarks/relabel.py --data runs/lerobot224 --arch RN50 --backends openvino    # RN50, 224 px
    python benchmarks/relabel.py --data runs/study/data/train --memory [--max-frames 1800]  # peak memory

`--scaling` times whole `liv relabel` commands on one machine: one process (all the cores, and one
thread); N shards side by side (one thread each); `--engine ray` with 1 actor (all the cores) and N
actors (one core each). Each is written as shards and merged, so the part files' times give the seconds
to the first part (start-up) and the frames/s after it; the outputs must be equal (--save FILE.json):

    python benchmarks/relabel.py --data runs/study/data/train --scaling --save benchmarks/relabel_scaling.json

`--memory` runs the relabelling alone and samples resident anonymous memory every 50 ms: its peak above the
level once the model is built should not grow with the dataset (frames stream in chunks).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

import open_liv
from open_liv.data import open_dataset
from open_liv.relabelling import DatasetSource, chunk_episodes, relabel_dataset
from open_liv.reward import encode_frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--arch", default="tiny-rn")
    parser.add_argument("--backends", nargs="+", default=["openvino"])
    parser.add_argument("--max-frames", type=int, default=None, help="use the first episodes up to this many frames")
    parser.add_argument("--memory", action="store_true", help="only the relabelling, with its peak resident memory")
    parser.add_argument("--scaling", action="store_true", help="whole commands: one process, shards, Ray actors")
    parser.add_argument("--part-frames", type=int, default=512, help="--scaling: rows per part (a Ray task)")
    parser.add_argument("--save", type=Path, default=None, help="--scaling: the measurements as JSON")
    args = parser.parse_args()
    if args.scaling:
        return scaling(args)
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
    start = time.perf_counter()
    decoded = [source.frames(c.episode, c.start, c.stop) for c in chunk_episodes(source.lengths)]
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


def _timed(commands: list[list[str]], threads: int) -> tuple[float, float, list[str]]:
    """`commands` run side by side (each with `threads` torch threads): their start time, wall seconds and
    what each said."""
    import os
    import subprocess

    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    started = time.time()
    runs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env) for c in commands]
    said = [r.communicate()[0] for r in runs]
    seconds = time.time() - started
    for r, text in zip(runs, said):
        if r.returncode:
            raise SystemExit(f"{' '.join(r.args)} failed:\n{text}")
    return started, seconds, said


def _parts_timeline(folders: list[Path], started: float) -> dict:
    """From the part files' times: seconds to the first part, and the rows/s after it (all folders together)."""
    import pyarrow.parquet as pq

    parts = sorted((p.stat().st_mtime, pq.read_metadata(p).num_rows) for f in folders for p in f.glob("part-*.parquet"))
    first, last = parts[0][0], parts[-1][0]
    rows_after = sum(n for _, n in parts[1:])
    steady = rows_after / (last - first) if last > first else None
    return {"first_part_s": first - started, "steady_frames_per_s": steady, "parts": len(parts)}


def scaling(args) -> None:
    """`liv relabel` as one process, as shards side by side, and on Ray with 1 and N actors: the whole
    commands' wall time (start-up included), the seconds to the first part and the frames/s after it (from
    the part files' times: every run is written as shards, then merged); the outputs must be equal."""
    import filecmp
    import json
    import os
    import shutil
    import sys

    from studylib import cpu_name

    from open_liv.model import fast_dtype, numerics_path

    cpu = torch.device("cpu")
    machine = f"{cpu_name()} / {numerics_path(cpu, fast_dtype(cpu))}"
    cores = os.cpu_count() or 1
    dataset = open_dataset(args.data)
    frames, episodes = sum(ep.length for ep in dataset.episodes), len(dataset.episodes)
    liv = [sys.executable, "-m", "open_liv", "relabel", "--model", args.arch, "--data", str(args.data),
           "--text-from-task", "--part-frames", str(args.part_frames), "--backend", args.backends[0]]
    ray = ["--engine", "ray", "--actor-cpus"]
    runs = [("1 process", cores, 1, []), ("1 process, 1 thread", 1, 1, []),
            (f"{cores} shards side by side", 1, cores, []),
            ("ray, 1 actor", cores, 1, ray + [str(cores), "--actors", "1"]),
            (f"ray, {cores} actors", 1, 1, ray + ["1", "--actors", str(cores)])]
    print(f"# liv relabel scaling: {args.data} ({episodes} episodes, {frames} frames), {args.arch} random weights, "
          f"backend {args.backends[0]}, parts of {args.part_frames} rows; {machine}, {cores} cores")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, (name, threads, shards, extra) in enumerate(runs):
            out = ["--out", str(Path(tmp) / f"run{k}.parquet")]
            started, seconds, _ = _timed([liv + out + extra + ["--shard", f"{i}/{shards}"] for i in range(shards)],
                                         threads)
            folders = [Path(tmp) / f"run{k}.parquet.shard-{i}-of-{shards}.parts" for i in range(shards)]
            row = {"run": name, "threads": threads, "seconds": seconds, **_parts_timeline(folders, started)}
            _, row["merge_seconds"], _ = _timed([liv + out + ["--merge"]], cores)
            rows.append(row)
            print(f"{name:<22} {seconds:6.1f} s whole ({frames / seconds:4.0f} frames/s); first part after "
                  f"{row['first_part_s']:5.1f} s, then {row['steady_frames_per_s']:4.0f} frames/s; merge "
                  f"{row['merge_seconds']:.1f} s")
        # equal bytes where the threads are equal (a reduction's last bits follow the thread count)
        pairs = [(0, 3), (1, 2), (2, 4)]
        equal = {f"{runs[a][0]} = {runs[b][0]}": filecmp.cmp(Path(tmp) / f"run{a}.parquet",
                                                              Path(tmp) / f"run{b}.parquet", shallow=False)
                 for a, b in pairs}
        shutil.rmtree(tmp, ignore_errors=True)
    print("equal files: " + ", ".join(f"{k}: {v}" for k, v in equal.items()))
    one, ray1 = rows[0], rows[3]
    per_episode = (1 / ray1["steady_frames_per_s"] - 1 / one["steady_frames_per_s"]) * frames / episodes
    start_up = ray1["first_part_s"] - one["first_part_s"]
    print(f"Ray against one process (1 actor of {cores} threads vs {cores} threads): {start_up:+.1f} s more to the "
          f"first part, then {per_episode * 1000:+.0f} ms per episode ({frames / episodes:.0f} frames)")
    if args.save:
        args.save.write_text(json.dumps({"data": str(args.data), "frames": frames, "episodes": episodes,
                                         "arch": args.arch, "backend": args.backends[0], "machine": machine,
                                         "cores": cores, "part_frames": args.part_frames, "runs": rows,
                                         "equal": equal, "ray_start_up_s": start_up,
                                         "ray_overhead_s_per_episode": per_episode}, indent=2) + "\n")


if __name__ == "__main__":
    main()
