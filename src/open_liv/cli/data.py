"""`liv data check`."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import tyro

from ..flags import Read, optional_flags
from ..readoptions import ReadOptions


@optional_flags
@dataclass
class DataCheckArgs:
    """Validate a dataset (LeRobot v3.0/v2.1, LIV manifest, EPIC-KITCHENS CSV, videos + annotations.jsonl):
    print a summary and every problem found; exit status 1 when anything is broken."""

    path: tyro.conf.Positional[Path]
    """Dataset folder or annotation file."""
    format: Optional[str] = None
    """Override the detected format (lerobot, liv-manifest, epic-kitchens, videos)."""
    read: Read = field(default_factory=ReadOptions)
    sample: Optional[int] = None
    """Fully decode only N episodes (evenly spread) and the first, middle and last frame of the rest
    (default: decode every frame of every episode)."""
    samples: int = 20
    """Sampler draws used to measure samples/s (0: skip)."""
    json: bool = False
    """Print the report as JSON."""


def data_check(args: DataCheckArgs) -> int:
    from ..data.check import check_dataset

    report = check_dataset(args.path, format=args.format, camera=args.read.camera,
                           frame_offset=args.read.frame_offset, samples=args.samples, sample=args.sample,
                           progress=not args.json)
    print(json.dumps(report.to_dict(), indent=2) if args.json else "\n".join(report.lines()))
    return 0 if report.ok else 1


def data_check_command():
    return DataCheckArgs, data_check
