"""`liv train`, `liv bc train`, `liv bc eval`: the learners' flags (the library's configs, with a
preset and --resume) and what they print."""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal, Optional

import tyro

from ..flags import optional_flags
from ..modelspec import ModelSpec


def flags_given(argv: list[str], config_type, nested: dict[str, type] | None = None) -> set[str]:
    """The config fields named by the flags in `argv` (`--lr 1`, `--lr=1`, `--no-progress`). `nested`:
    fields whose sub-config's flags appear unprefixed (ModelSpec's --model ... as `encoder`)."""
    names = {f.name for f in dataclasses.fields(config_type)}
    owners = {f.name: field_name for field_name, sub in (nested or {}).items() for f in dataclasses.fields(sub)}
    given = set()
    for token in argv:
        if not token.startswith("--"):
            continue
        name = token[2:].split("=", 1)[0].replace("-", "_")
        if name not in names and name not in owners and name.startswith("no_"):
            name = name[3:]
        if name in owners:
            given.add(owners[name])
        elif name in names:
            given.add(name)
    return given


def _preset_name(name: str | None, presets: dict, command: str) -> str | None:
    if name is not None and name not in presets:
        raise SystemExit(f"liv {command}: --preset takes one of {', '.join(presets)}; got {name!r}")
    return name


def _train_args():
    """`liv train`'s flags: the library's TrainConfig (unprefixed) and the preset it starts from."""
    from ..training import TrainConfig  # here, not at import: torch is heavy for `liv --help`

    preset_help = tyro.conf.arg(metavar="NAME", help_behavior_hint="(optional)",
                                help="finetune, pretrain, cpu-small or cpu-small-vipl: its settings, under the "
                                     "flags given.")
    from ..training import PRESETS, RESUMABLE

    args = dataclasses.make_dataclass("TrainArgs", [
        ("config", tyro.conf.OmitArgPrefixes[optional_flags(TrainConfig)]),
        ("preset", Annotated[Optional[str], preset_help], None)])
    args.__doc__ = (TrainConfig.__doc__ or "") + (
        f" Presets (--preset NAME): {', '.join(PRESETS)}; the flags given override the preset's settings."
        f" --resume RUN continues a run; it may change only --{', --'.join(f.replace('_', '-') for f in RESUMABLE)}"
        " (--steps N extends it to N total steps).")
    return args


def train(args, argv: list[str]) -> int:
    """`liv train [--preset finetune|pretrain|cpu-small|cpu-small-vipl] --data D ...`, or
    `liv train --resume RUN [--steps N]`."""
    from ..jobs import apply_preset
    from ..training import PRESETS, TrainConfig, resume_config, train

    preset = _preset_name(args.preset, PRESETS, "train")
    config, given = args.config, flags_given(argv, TrainConfig)
    if config.resume is not None:
        changes = {k: getattr(config, k) for k in given if k != "resume"}
        if preset is not None:
            changes["preset"] = preset  # refused by the resume rule: the run keeps its own settings
        config = resume_config(config.resume, **changes)
    elif preset is not None:
        config = apply_preset(PRESETS[preset], {k: getattr(config, k) for k in given})
    result = train(config)
    if result.stopped_by:
        from ..runs import resume_line

        print(resume_line("train", result.step, result.stopped_by, f"liv train --resume {result.run}"),
              file=sys.stderr)
        return result.exit_code
    if result.final is None:  # not rank 0 of a torchrun job
        return 0
    print(f"trained {result.step} steps in {result.seconds / 60:.1f} min -> {result.final} (metrics: "
          f"{result.run / 'metrics.jsonl'}"
          + (f"; stopped by --minutes {config.minutes:g}" if result.out_of_time else "")
          + (f"; {result.skipped_nonfinite} non-finite steps skipped" if result.skipped_nonfinite else "") + ")")
    return 0


def _bc_train_args():
    """`liv bc train`'s flags: the library's BCConfig (its encoder's as --model ...), the preset it
    starts from, and --resume."""
    from ..policy import BCConfig

    config = optional_flags(BCConfig)
    args = dataclasses.make_dataclass("BCTrainArgs", [
        ("config", tyro.conf.OmitArgPrefixes[config], field(default_factory=lambda: config(out=tyro.MISSING))),
        ("preset", Literal["default", "metaworld-paper"], field(default="default")),
        ("resume", bool, field(default=False))])
    args.__doc__ = """Behaviour cloning on frozen embeddings (the paper's LCBC): every frame of the demo dataset's
    expert episodes is embedded once by the frozen encoder (cached on disk, keyed by the weights, the
    dataset, preprocessing, precision and backend), and an MLP learns the action from [image embedding,
    task encoding, proprioception] with MSE. Writes RUN/policy.json, RUN/checkpoints/, RUN/metrics.jsonl.
    --resume continues the run in --out from its last checkpoint (only --steps may change)."""
    return args


def bc_train(args, argv: list[str]) -> int:
    from ..jobs import apply_preset
    from ..policy import PRESETS, BCConfig, resume_bc, train_bc

    config = args.config
    given = flags_given(argv, BCConfig, nested={"encoder": ModelSpec}) - {"out"}
    if args.resume:
        changes = {k: getattr(config, k) for k in given - {"encoder"}}
        changes |= {k: getattr(config.encoder, k) for k in flags_given(argv, ModelSpec)}  # named by their flags
        if "preset" in flags_given(argv, args):
            changes["preset"] = args.preset  # refused by the resume rule: the run keeps its own settings
        result = resume_bc(config.out, **changes)
    else:
        given |= {"data", "out", "encoder"}  # never a preset's
        result = train_bc(apply_preset(PRESETS[args.preset], {k: getattr(config, k) for k in given}))
    if result["stopped_by"]:
        from ..runs import EXIT_CODES, resume_line

        print(resume_line("bc train", result["step"], result["stopped_by"], f"liv bc train --out {result['run']} "
                          f"--resume"), file=sys.stderr)
        return EXIT_CODES[result["stopped_by"]]
    if result["trained"] == 0:
        print(f"{result['run']} is at step {result['step']} already (its last logged loss {result['loss']:.4f}); "
              f"nothing to train: give --steps N > {result['step']} to continue it")
        return 0
    skipped = ", ".join(f"{n} {'failure' if k == 'not expert' else 'unsuccessful expert'} episodes"
                        for k, n in result["skipped"].items())
    print(f"trained {result['run']} to step {result['step']} on {result['frames']} frames (loss {result['loss']:.4f}, "
          f"{result['seconds']:.0f} s)" + (f"; skipped {skipped}" if skipped else ""))
    return 0


@optional_flags
@dataclass
class BCEvalArgs:
    """Roll out a `liv bc train` run's checkpoints in the suite of its demos (MetaWorld, the kitchen) on held-out
    placements (never the demos'), each frame rendered at the training size and camera and embedded by the same
    frozen encoder. Success = the suite's flag at any step within --max-steps. Writes RUN/eval.json (per task and
    checkpoint; the best and the last), success entries in RUN/metrics.jsonl, RUN/success.png and
    RUN/videos/ (MP4 + GIF with the instruction on the frame)."""

    run: Path
    """A `liv bc train` run folder."""
    episodes_per_task: int = 10
    max_steps: int = 150
    """Step limit per episode (about twice the expert's episode length)."""
    checkpoints: str = "all"
    """all, last, or comma-separated steps."""
    tasks: Optional[list[str]] = None
    """Tasks to roll out (default: the ones the policy was trained on)."""
    workers: Optional[int] = None
    """Processes, tasks split between them (default: one per core, at most one per task)."""
    videos: Optional[int] = None
    """Episodes per task filmed at the last checkpoint, successes and failures in turn (default: the first
    success and the first failure of each task, where there are both; 0: none)."""
    placement_set: int = 0
    """Which disjoint set of --episodes-per-task placements per task to roll out on (0, 1, ...): give each
    policy seed its own set so that placement noise shows in the spread between seeds."""
    suite: Optional[str] = None
    """The suite to roll out in (default: the one the policy's demos were made in; another is refused)."""


def best_line(summary: dict) -> str:
    """`liv bc eval`'s line on the best and the last checkpoint; a tie names the steps it was picked from."""
    tied = summary.get("best_tied_with") or []
    return (f"best step {summary['best']} ({summary['best_mean_success']:.0%}; the best of "
            f"{len(summary['checkpoints'])} evaluated checkpoints, an optimistic pick"
            + (f"; tied with step{'s' if len(tied) > 1 else ''} {', '.join(map(str, tied))}, and of tied "
               f"checkpoints the latest is picked" if tied else "")
            + f"), last step {summary['last']} ({summary['last_mean_success']:.0%})"
            + (f"; rendered vs h264 frame embeddings: mean cosine {summary['h264_cosine']:.4f}"
               if summary["h264_cosine"] is not None else ""))


def bc_eval(args: BCEvalArgs) -> int:
    from ..policy import evaluate_run

    summary = evaluate_run(args.run, episodes_per_task=args.episodes_per_task, max_steps=args.max_steps,
                           checkpoints=args.checkpoints, tasks=args.tasks, workers=args.workers, videos=args.videos,
                           placement_set=args.placement_set, suite=args.suite)
    steps = sorted(summary["checkpoints"], key=int)
    tasks = summary["tasks"]
    print(f"{'step':>8} " + " ".join(f"{t:>14}" for t in tasks) + f" {'mean':>6}")
    for s in steps:
        c = summary["checkpoints"][s]
        print(f"{s:>8} " + " ".join(f"{c['per_task'][t]['successes']:>7}/{c['per_task'][t]['episodes']:<6}"
                                     for t in tasks) + f" {c['mean_success']:>6.0%}")
    print(best_line(summary))
    filmed = summary.get("videos", [])
    print(f"wrote {args.run}/eval.json, success.png" + (f", videos/ ({len(filmed)} episodes: "
                                                        f"{', '.join(filmed)})" if filmed else ""))
    return 0


def train_command():
    return _train_args(), train


def bc_train_command():
    return _bc_train_args(), bc_train


def bc_eval_command():
    return BCEvalArgs, bc_eval
