"""What `liv relabel --into`'s independent copy costs: writing the rewarded dataset with its videos copied
(the default; a reflink where the file system has one) against hard-linked (`--link-videos`), and both
against the relabelling itself (decode + encode), in one process on the same dataset.

    liv demos metaworld --out runs/lerobot224 --tasks button-press drawer-open --episodes 10 --size 224
    python benchmarks/into.py --data runs/lerobot224 [--repeats 3]

Prints seconds per write (median of the repeats), the videos' bytes, and the share of the relabelling's
time each write adds. The page cache is warm for both (the source was just read), as after a relabelling.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq

import open_liv
from open_liv.data import open_dataset
from open_liv.relabelling import reward_metadata, write_rewarded_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--arch", default="tiny-rn")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    model = open_liv.create_model(args.arch)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        start = time.perf_counter()
        result = open_liv.relabel_dataset(model, args.data, tmp / "r.parquet", text_from_task=True, progress=False)
        relabel_s = time.perf_counter() - start
        rewards = pq.read_table(tmp / "r.parquet")
        metadata = reward_metadata(tmp / "r.parquet")
        dataset = open_dataset(args.data)
        videos = sum(p.stat().st_size for p in Path(args.data).rglob("*.mp4"))
        print(f"{args.data}: {result['frames']} frames, {len(dataset)} episodes, videos {videos / 2**20:.1f} MiB; "
              f"relabel ({args.arch}, to parquet) {relabel_s:.2f} s")
        for link in (False, True):
            times, placed = [], {}
            for k in range(args.repeats):
                target = tmp / f"new_{int(link)}_{k}"
                start = time.perf_counter()
                placed = write_rewarded_dataset(dataset, rewards, target, metadata, link_videos=link)
                times.append(time.perf_counter() - start)
            median = statistics.median(times)
            how = ", ".join(f"{n} {kind}" for kind, n in placed.items() if n)
            print(f"  --into write, videos {'hard-linked' if link else 'copied'} ({how}): {median:.3f} s "
                  f"(median of {args.repeats}; {median / relabel_s:.1%} of the relabelling)")


if __name__ == "__main__":
    main()
