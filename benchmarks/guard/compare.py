"""Compare result JSON files (two folders, or two files), leaving out wall-clock timings and the run
folders' own paths (ROOTS: path prefixes replaced before comparing); floats compare exactly.

    python benchmarks/guard/compare.py OLD NEW [ROOT ...]
"""

import json
import pathlib
import re
import sys

TIMING = re.compile(r"(^|_)(seconds|minutes|wall|time|elapsed)($|_)|_s$|seconds_split|seconds_per_episode")


def clean(x, roots):
    if isinstance(x, dict):
        return {k: clean(v, roots) for k, v in x.items() if not TIMING.search(k)}
    if isinstance(x, list):
        return [clean(v, roots) for v in x]
    if isinstance(x, str):
        for r in roots:
            x = x.replace(r, "ROOT")
        return x
    return x



def diff(a, b, path=""):
    if type(a) is not type(b):
        return [f"{path}: {a!r} vs {b!r}"]
    if isinstance(a, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(f"{path}.{k}: only in {'new' if k not in a else 'old'}")
            else:
                out += diff(a[k], b[k], f"{path}.{k}")
        return out
    if isinstance(a, list):
        if len(a) != len(b):
            return [f"{path}: length {len(a)} vs {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in diff(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {a!r} vs {b!r}"]



old_dir, new_dir = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
roots = sys.argv[3:]
files = sorted(p.relative_to(old_dir) for p in old_dir.rglob("*.json")) if old_dir.is_dir() else [None]
bad = 0
for rel in files:
    a_path = old_dir / rel if rel else old_dir
    b_path = new_dir / rel if rel else new_dir
    if not b_path.exists():
        print(f"MISSING {b_path}")
        bad += 1
        continue
    d = diff(clean(json.loads(a_path.read_text()), roots), clean(json.loads(b_path.read_text()), roots))
    if d:
        bad += 1
        print(f"DIFFER {rel or a_path}: {len(d)} differences, e.g. {d[:3]}")
print(f"{len(files)} files, {bad} differ")
