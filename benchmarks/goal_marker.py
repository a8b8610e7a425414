"""What MetaWorld's goal marker changes: the reward study's LIV row and the LCBC study's LIV policies,
trained and scored with the marker drawn (the studies as they are) and hidden (`--hide-goal-marker`),
compared by the verdict rule (studylib). Reads the saved results only; the runs themselves are

    python benchmarks/study_rewards.py --out runs/study-nomarker --results benchmarks/study_rewards/no-marker \\
        --rows untrained liv --seeds 2 --hide-goal-marker
    python benchmarks/study_bc.py --out runs/study_bc_nomarker --reward-out runs/study-nomarker \\
        --results benchmarks/study_bc/no-marker --encoders liv --encoder-seeds 1 --seeds 2 \\
        --placements per-policy --checkpoints last --hide-goal-marker

and this script writes benchmarks/study_rewards/no-marker/compare.md.
"""

from __future__ import annotations

import json
from pathlib import Path

import studylib

HERE = Path(__file__).resolve().parent
TASK_ORDER = ("open the drawer", "close the drawer", "open the door", "press the button", "turn the faucet on",
              "turn the faucet off")


def load(folder: Path, pattern: str) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(folder.glob(pattern))]


def reward_lines(shown: list[dict], hidden: list[dict]) -> list[str]:
    """LIV's reward with the marker drawn vs hidden: the same held-out episodes (same placements and
    actions, rendered either way), so the per-episode VOC pairs by episode; seeds pair by seed."""
    from study_rewards import episode_vocs

    lines = ["| metric (test split) | marker drawn | marker hidden |", "|---|---|---|"]
    for metric in ("voc_text", "voc_image", "goal_accuracy", "success_auc"):
        lines.append(f"| {metric} | {studylib.mean_std([r[metric] for r in shown])} (n {len(shown)}) | "
                     f"{studylib.mean_std([r[metric] for r in hidden])} (n {len(hidden)}) |")
    for task in TASK_ORDER:
        lines.append(f"| text VOC, {task} | {studylib.mean_std([r['voc_per_task'][task] for r in shown])} | "
                     f"{studylib.mean_std([r['voc_per_task'][task] for r in hidden])} |")
    claims = []
    for metric, key in (("voc_text", "value_text"), ("voc_image", "value_image")):
        seeds = sorted({r["seed"] for r in shown} & {r["seed"] for r in hidden})
        by_seed = ({r["seed"]: r for r in runs} for runs in (shown, hidden))
        a_runs, b_runs = by_seed
        paired = studylib.paired_error([episode_vocs(a_runs[s], key) for s in seeds],
                                       [episode_vocs(b_runs[s], key) for s in seeds])
        a = studylib.estimate([r[metric] for r in shown], studylib.episode_error([episode_vocs(r, key) for r in shown]))
        b = studylib.estimate([r[metric] for r in hidden],
                              studylib.episode_error([episode_vocs(r, key) for r in hidden]))
        label = "text VOC" if metric == "voc_text" else "image VOC"
        claims.append(studylib.Claim(f"the drawn marker raises LIV's {label} (a goal cue)", "drawn", a, "hidden", b,
                                     "a", ".2f", paired))
    return lines + ["", *studylib.claims_table(claims)]


def bc_lines(shown: list[dict], hidden: list[dict]) -> list[str]:
    import study_bc

    lines = []
    claims = []
    for config in ("liv__onehot", "liv__text"):
        a = [r for r in shown if r["config"] == config]
        b = [r for r in hidden if r["config"] == config]
        if a and b:
            what = config.replace("__", ", ")
            claims.append(studylib.Claim(f"the drawn marker raises LCBC success ({what})", "drawn",
                                         study_bc.row_estimate(a), "hidden", study_bc.row_estimate(b), "a", ".0%"))
    none_b = [r for r in hidden if r["config"] == "none__onehot"]
    # the same policy seeds on the same placement sets: a policy without images must come out the same
    none_a = [r for r in shown if r["config"] == "none__onehot" and r["seed"] in {b["seed"] for b in none_b}]
    if none_a and none_b:
        claims.append(studylib.Claim("no image: the marker cannot matter (a control of the two runs)", "drawn",
                                     study_bc.row_estimate(none_a), "hidden", study_bc.row_estimate(none_b), "a",
                                     ".0%"))
    return lines + studylib.claims_table(claims)


def same_study(a: Path, b: Path) -> None:
    """The two results folders must hold the same study but for the marker."""
    settings = [{k: v for k, v in json.loads((f / "settings.json").read_text()).items() if k != "hide_goal_marker"}
                for f in (a, b)]
    if settings[0] != settings[1]:
        differ = sorted(k for k in settings[0].keys() | settings[1].keys() if settings[0].get(k) != settings[1].get(k))
        raise SystemExit(f"{a} and {b} differ in more than the goal marker: {differ}")


def main() -> int:
    out = []
    hidden_r = load(HERE / "study_rewards" / "no-marker", "liv__seed*.json")
    if hidden_r:
        same_study(HERE / "study_rewards", HERE / "study_rewards" / "no-marker")
    seeds = {r["seed"] for r in hidden_r}  # both sides on the seeds both have
    shown_r = [r for r in load(HERE / "study_rewards", "liv__seed*.json") if r["seed"] in seeds]
    if hidden_r:
        out += ["Reward study, LIV row (tiny-rn from scratch, 600 steps; the held-out episodes are the same "
                "placements and actions rendered with and without the marker):", "", *reward_lines(shown_r, hidden_r)]
    shown_b = [r for r in load(HERE / "study_bc" / "seeds", "*__seed*.json") if r.get("encoder_seed") in (1, None)]
    hidden_b = load(HERE / "study_bc" / "no-marker", "*__seed*.json")
    if hidden_b and shown_b:
        keep = lambda r: {k: v for k, v in r["settings"].items() if k not in ("hide_goal_marker", "encoder_seeds")}  # noqa: E731
        if keep(shown_b[0]) != keep(hidden_b[0]):
            raise SystemExit(f"the LCBC results differ in more than the goal marker: {keep(shown_b[0])} vs "
                             f"{keep(hidden_b[0])}")
        out += ["", "LCBC study, encoder seed 1 (each drawn or hidden encoder trained on its own renders), each policy "
                "on its own placements:", "", *bc_lines(shown_b, hidden_b)]
    out += ["", "By the verdict rule: 'agree' when the drawn marker scores decidedly higher, 'disagree' when "
            "decidedly lower, 'inconclusive' when the gap is inside the spread."]
    text = "\n".join(out) + "\n"
    target = HERE / "study_rewards" / "no-marker" / "compare.md"
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(text)
    print(text)
    print(f"wrote {target}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
