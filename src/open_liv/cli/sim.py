"""`liv plan`, `liv demos --suite SUITE` (`liv demos metaworld`), `liv quickstart`: the commands that reach
a simulator."""

from __future__ import annotations

import tyro

from ..flags import optional_flags


def plan(args) -> int:
    try:
        import gymnasium  # noqa: F401

        from ..envs.rendering import select_gl_backend  # noqa: F401 (the sim extra is optional)
    except ImportError as e:
        raise SystemExit(f"liv plan needs the simulation extra: pip install 'open-liv[sim]' ({e})") from None
    from ..planning import run_plan

    summary = run_plan(args)
    split = summary["seconds_split"]
    if not summary["episodes"]:
        raise RuntimeError(f"the scripted expert never succeeded from the {summary['skipped']} placements, so no "
                           f"episode could start; nothing was planned")
    scored_by = ("random actions (no reward)" if summary["planner"] == "random"
                 else f"{summary['planner']} on the {summary['reward']} reward")
    print(f"{summary['task']}: {summary['successes']}/{summary['episodes']} episodes solved "
          f"({summary['success_rate']:.0%}) with {scored_by}"
          + (f" toward \"{summary['text']}\"" if summary["text"] else "")
          + (f"; {summary['skipped']} placements skipped (the expert never succeeded)" if summary["skipped"] else ""))
    if summary.get("candidate_success_rate") is not None:
        print(f"search ceiling: in {summary['candidate_success_rate']:.0%} of the episodes some sequence the planner "
              f"tried reached success (what a perfect scorer of the same candidates could have solved)")
    reference = summary.get("oracle_reference")
    k = summary["steps_before_success"]
    if reference is not None and reference["success_rate"] < 0.5:
        from ..planning import warm_start_steps

        at = "from this warm start" if reference["steps_before_success"] == k else (
            f"already from {reference['steps_before_success']} steps before success")
        print(f"note: in the planning study the oracle (MetaWorld's shaped reward of the final state, one CEM plan "
              f"of 200 x 20) solved {reference['success_rate']:.0%} of {reference['episodes']} {summary['task']} "
              f"episodes {at}: {k} steps before success is a hard start; the study's warm start for "
              f"{summary['task']} is {warm_start_steps(summary['task'])} (the default)")
    print(f"{summary['seconds_per_episode']:.1f} s per episode (physics {split['physics']:.1f} s, rendering "
          f"{split['render']:.1f} s, reward {split['score']:.1f} s)")
    print(f"wrote {args.out}/summary.json, values.png, episodes/" + (", videos/" if args.videos else ""))
    return 0


def _demo_config():
    try:
        from ..envs.demos import DemoConfig
    except ImportError as e:  # the sim extra is optional
        raise SystemExit(f"liv demos needs the simulation extra: pip install 'open-liv[sim]' ({e})") from None
    return DemoConfig


def demos(args) -> int:
    import time

    from ..envs.demos import generate

    start = time.perf_counter()
    summary = generate(args)
    elapsed = time.perf_counter() - start
    print("\n".join(summary.lines()))
    print(f"wrote {args.out} in {elapsed:.0f} s ({summary.frames / elapsed:.0f} frames/s with physics, rendering "
          f"and encoding)")
    return 0


def quickstart(args) -> int:
    import time

    from ..quickstart import format_table, run_quickstart

    _demo_config()  # the MetaWorld extra, or a clear message
    start = time.perf_counter()
    result = run_quickstart(args)
    m = result.metrics
    tasks = len(m['config']['tasks'])
    print(f"\nheld-out split: {m['trained']['episodes']} episodes "
          f"({m['trained']['successful_episodes']} successful) of "
          f"{tasks} task{'s' if tasks != 1 else ''}; trained {m['train_steps']} steps in "
          f"{m['train_seconds'] / 60:.1f} min\n")
    print(format_table(m))
    print(f"\n{'continued' if result.resumed else 'finished'} in {(time.perf_counter() - start) / 60:.1f} min "
          f"(stages: " + ", ".join(f"{k} {v:.0f} s" for k, v in result.seconds.items()) + ")")
    print("files: " + ", ".join(str(p) for p in result.files[:4]) + f", {result.out / 'eval'}/<model>/curve_*.png")
    return 0


def plan_command():
    from ..planning.config import PlanArgs

    return tyro.conf.OmitArgPrefixes[optional_flags(PlanArgs)], plan


def demos_command():
    return optional_flags(_demo_config()), demos


def quickstart_command():
    from ..quickstart import QuickstartConfig

    return optional_flags(QuickstartConfig), quickstart
