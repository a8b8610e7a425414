"""`liv reward`, `liv eval-reward`, `liv embed`, `liv relabel`, `liv report`: each calls its job
(`scoring`, `relabelling`, `report`, where its Args live too) and prints what it returns."""

from __future__ import annotations


def reward(args) -> int:
    from ..scoring import reward as reward_job

    summary = reward_job(args)
    width = max(5, *(len(n) for n in summary["values"]))  # " text" and "image" align, as before
    for n, v in summary["values"].items():
        goal = summary["goals"][n]
        # a single text or image is the one the user typed; numbered goals say which is which
        which = ("" if n in ("text", "image") else f' ("{goal["text"]}")' if "text" in goal
                 else f" ({goal.get('image') or 'an image'})")
        print(f"{n:>{width}} goal: VOC {summary['voc'][n]:+.3f}, value {v[0]:+.4f} -> {v[-1]:+.4f} over {len(v)} "
              f"frames, summed reward {sum(summary['rewards'][n]):+.4f}{which}")
    print(f"wrote {args.out}/values.csv, values.json, reward_curve.png"
          + (", reward_curve.gif" if args.animate else ""))
    return 0


def eval_reward(args) -> int:
    from ..evaluation import format_evaluation
    from ..scoring import eval_reward as eval_reward_job

    result = eval_reward_job(args)
    print("\n".join(format_evaluation(result)))
    print(f"wrote {args.out}/metrics.json, curves.json" + (", confusion.png" if "confusion" in result else "")
          + ", curve_*.png")
    return 0


def embed(args) -> int:
    from ..scoring import embed as embed_job

    written = embed_job(args)
    print(f"wrote {args.out}/frames.parquet ({written['frames']} x {written['embed_dim']}) and episodes.parquet "
          f"({written['episodes']} x {written['embed_dim']})")
    return 0


def relabel(args) -> int:
    from ..relabelling import relabel as relabel_job

    result = relabel_job(args)
    this_run = result["frames_this_run"]
    rate = f"{this_run / max(result['seconds'], 1e-9):.0f} frames/s" + (", Ray's start-up included"
                                                                        if args.engine == "ray" else "")
    if result["shard"] is not None:
        index, count = result["shard"]
        print(f"shard {index}/{count}: {result['episodes']} episodes ({result['frames']} frames; "
              + (f"{this_run} scored this run, {rate}" if this_run else "nothing left to score") + f") in "
              f"{result['parts']}; when all {count} shards are done, run the same command with --merge "
              f"instead of --shard")
        return 0
    wrote = " and ".join(str(p) for p in (result["file"], result["dataset"]) if p is not None)
    how = ("merged from the shards" if args.merge else f"{this_run} relabelled this run, {rate}"
           if this_run < result["frames"] else rate)
    print(f"wrote {wrote}: {result['transitions']} transitions of {result['episodes']} episodes "
          f"({result['frames']} frames; {how})")
    if result["videos"] is not None:
        placed = ", ".join(f"{n} {how}" for how, n in result["videos"].items() if n) or "none"
        print(f"videos of {args.into}: {placed}" + ("" if args.link_videos else " (independent of the source)")
              + f"; next.reward on each episode's last frame: {args.last_frame}")
    return 0


def report(args) -> int:
    from ..report import report as report_job

    path = report_job(args)
    print(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MB; open it in a browser, no server needed)")
    return 0


def reward_command():
    from ..scoring import RewardArgs

    return RewardArgs, reward


def eval_reward_command():
    from ..scoring import EvalRewardArgs

    return EvalRewardArgs, eval_reward


def embed_command():
    from ..scoring import EmbedArgs

    return EmbedArgs, embed


def relabel_command():
    from ..relabelling import RelabelArgs

    return RelabelArgs, relabel


def report_command():
    from ..report import ReportArgs

    return ReportArgs, report
