"""`liv rl train`, `liv rl eval`: SAC from a LIV reward (the library's RLConfig, with --resume) and what
they print."""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Optional

import tyro

from ..flags import optional_flags
from ..modelspec import ModelSpec
from .learners import flags_given


def _rl_train_args():
    from ..rl.learner import RL_RESUMABLE, RLConfig

    config = optional_flags(RLConfig)
    resume_help = tyro.conf.arg(metavar="RUN", help_behavior_hint="(optional)",
                                help="Continue the run in RUN from its last checkpoint, replay buffer included "
                                     f"(only --{', --'.join(RL_RESUMABLE)} may change).")
    args = dataclasses.make_dataclass("RLTrainArgs", [
        ("config", tyro.conf.OmitArgPrefixes[config], field(default_factory=config)),
        ("resume", Annotated[Optional[Path], resume_help], None)])
    args.__doc__ = """SAC (Stable-Baselines3) on a suite task's state vector (MetaWorld, the kitchen: --suite),
    learning from a reward of the rendered frames through --model (a text or an image goal), the suite's
    shaped reward (oracle-dense), the sparse success or the mix. The policy never sees pixels: what is
    tested is the reward. Writes RUN/rl.json, RUN/checkpoints/ (with the replay buffer), RUN/metrics.jsonl,
    RUN/curves.png and RUN/videos/ (the last evaluation). Ctrl-C or SIGTERM checkpoints and prints the
    command that continues the run."""
    return args


def rl_train(args, argv: list[str]) -> int:
    from ..rl.learner import RLConfig, resume_rl, train_rl

    config = args.config
    if args.resume is not None:
        given = flags_given(argv, RLConfig, nested={"reward_model": ModelSpec}) - {"reward_model"}
        changes = {k: getattr(config, k) for k in given}
        changes |= {k: getattr(config.reward_model, k) for k in flags_given(argv, ModelSpec)}
        result = resume_rl(args.resume, **changes)
    else:
        result = train_rl(config)
    if result.stopped_by:
        from ..runs import resume_line

        print(resume_line("rl train", result.step, result.stopped_by, f"liv rl train --resume {result.run}"),
              file=sys.stderr)
        return result.exit_code
    last = result.last_eval
    print(f"trained {result.run} to {result.step} env steps in {result.seconds / 60:.1f} min"
          + (f"; held-out success {last['metrics']['eval/success_rate']:.0%} over {last['metrics']['eval/episodes']} "
             f"episodes (env return {last['metrics']['eval/env_return']:.1f})" if last else "")
          + f"; curves: {result.run / 'curves.png'}")
    return 0


@optional_flags
@dataclass
class RLEvalArgs:
    """Roll out a `liv rl train` run's policy (deterministic actions) on held-out placements (the table's
    rl/eval range), scored in the run's reward and the suite's own. Writes RUN/eval.json and RUN/videos/ (the
    first success and the first failure, with the instruction and the value curve drawn on)."""

    run: Path
    """A `liv rl train` run folder."""
    episodes: int = 20
    placement_set: int = 0
    """Which disjoint set of --episodes placements (0 is the one training evaluated on)."""
    checkpoint: Optional[Path] = None
    """A checkpoint file of the run (default: its last)."""
    videos: bool = True


def rl_eval(args: RLEvalArgs) -> int:
    from ..rl.evaluate import evaluate_run

    summary = evaluate_run(args.run, episodes=args.episodes, placement_set=args.placement_set,
                           checkpoint=args.checkpoint, videos=args.videos)
    m = summary["metrics"]
    wins = sum(e["success"] for e in summary["episodes"])
    print(f"{summary['task']} ({summary['reward']} reward), step {summary['step']}: success "
          f"{wins}/{len(summary['episodes'])} ({m['eval/success_rate']:.0%}), "
          f"env return {m['eval/env_return']:.1f}, trained reward's return {m['eval/reward_return']:.3f}"
          + (f", final value {m['eval/final_value']:.3f}" if "eval/final_value" in m else ""))
    print(f"wrote {args.run}/eval.json" + (f", videos: {', '.join(Path(v).name for v in summary['videos'])}"
                                            if summary["videos"] else ""))
    return 0


def rl_train_command():
    return _rl_train_args(), rl_train


def rl_eval_command():
    return RLEvalArgs, rl_eval
