"""Does a reward follow the words? Text VOC of each held-out success under its own instruction and under
every other task's (`voc_other_text`), for every model the reward study has saved (OUT/runs/<row>__seed<k>).

A reward that grounds language rises toward its own instruction only (other-words VOC near 0); one that
tracks visual progress rises whatever it is told (other-words VOC near its own). The planning study's
random-goal control found the second in cpu-small; this measures it on the reward study's own sets
(validation: the split recipes are chosen on; mt1: MetaWorld's placement list), at no training cost.
Writes RESULTS/other_words.json (one entry per model, resumable) and prints the table.

    python benchmarks/other_words.py --out runs/study       # ~30 s per model and set on 2 cores
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SETS = ("validation", "mt1")


def main(argv=None) -> int:
    from open_liv.data import open_dataset
    from open_liv.evaluation import evaluate_dataset
    from open_liv.model import create_model

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("runs/study"), help="the reward study's OUT")
    parser.add_argument("--results", type=Path, default=HERE / "study_rewards")
    args = parser.parse_args(argv)
    path = args.results / "other_words.json"
    scores = json.loads(path.read_text()) if path.exists() else {}
    models = sorted(p.parent for p in (args.out / "runs").glob("*__seed*/final/model.safetensors"))
    if not models:
        raise SystemExit(f"{args.out}/runs: no finished reward-study model (run benchmarks/study_rewards.py)")
    for final in models:
        name = final.parent.name
        for set_name in SETS:
            key = f"{name}/{set_name}"
            if key in scores:
                continue
            data = args.out / "data" / set_name
            if not data.is_dir():
                raise SystemExit(f"{data}: the reward study's {set_name} set is missing (run the study once)")
            metrics = evaluate_dataset(create_model(final), open_dataset(data), progress=False)
            scores[key] = {k: metrics[k] for k in ("voc_text", "voc_other_text", "goal_accuracy", "success_auc")}
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(scores, indent=2) + "\n")
            print(f"{key}: " + ", ".join(f"{k} {v:.3f}" for k, v in scores[key].items()), flush=True)
    rows: dict[str, list[str]] = {}
    for key in scores:
        rows.setdefault(key.split("__seed")[0], []).append(key.split("/")[0])
    print("| row | seeds | " + " | ".join(f"{s}: own words | other words | gap" for s in SETS) + " |")
    print("|---|---|" + "---|---|---|" * len(SETS))
    for row, names in rows.items():
        names = sorted(set(names))
        cells = []
        for s in SETS:
            own = [scores[f"{n}/{s}"]["voc_text"] for n in names]
            other = [scores[f"{n}/{s}"]["voc_other_text"] for n in names]
            gap = np.subtract(own, other)
            cells += [f"{np.mean(own):.2f} ± {np.std(own):.2f}", f"{np.mean(other):.2f} ± {np.std(other):.2f}",
                      f"{np.mean(gap):.2f} ± {np.std(gap):.2f}"]
        print(f"| {row} | {len(names)} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
