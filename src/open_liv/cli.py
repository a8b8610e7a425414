"""The `liv` command: thin wrappers that parse flags, call the library and print."""

from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Callable, Literal, Optional

import tyro

from .flags import Model, Read, optional_flags
from .modelspec import ModelSpec
from .planning.config import PlanArgs
from .readoptions import ReadOptions


@optional_flags
@dataclass
class ModelsArgs:
    """List the model architectures with their input size, embedding width and size."""

    json: bool = False
    """Print JSON instead of a table."""


def models(args: ModelsArgs) -> int:
    import torch
    from open_clip.model import CLIP

    from .model import ModelConfig, list_models

    rows = []
    for arch in list_models():
        cfg = ModelConfig.from_arch(arch)
        with torch.device("meta"):  # shapes only, no memory
            params = sum(p.numel() for p in CLIP(**cfg.open_clip).parameters())
        tower = "ResNet" if isinstance(cfg.open_clip["vision_cfg"]["layers"], (list, tuple)) else "ViT"
        rows.append({"arch": arch, "image_tower": tower, "image_size": cfg.image_size,
                     "embed_dim": cfg.embed_dim, "parameters_m": round(params / 1e6, 1)})
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print(f"{'arch':<10} {'tower':<7} {'input px':>8} {'embed':>6} {'params (M)':>11}")
        for r in rows:
            print(f"{r['arch']:<10} {r['image_tower']:<7} {r['image_size']:>8} {r['embed_dim']:>6} "
                  f"{r['parameters_m']:>11}")
    return 0


@optional_flags
@dataclass
class ConvertArgs:
    """Convert foreign weights (released LIV model.pt, OpenAI CLIP .pt, open_clip files) into a model
    directory (config.json + model.safetensors) that loads safely and fast."""

    pretrained: Annotated[str, tyro.conf.arg(aliases=["-p"])]
    """A weights file, or a tag: `liv` (released LIV RN50) or `openai`."""
    out: Annotated[Path, tyro.conf.arg(aliases=["-o"])]
    """Output model directory."""
    arch: str = "RN50"
    """Architecture the weights belong to (see `liv models`)."""
    allow_torchscript: bool = False
    """Allow TorchScript archives (OpenAI's CLIP files); unpickling them runs code from the file."""


def convert(args: ConvertArgs) -> int:
    from .model import create_model

    model = create_model(args.arch, pretrained=args.pretrained, allow_torchscript=args.allow_torchscript,
                         precision="fp32")
    model.save_pretrained(args.out)
    n = sum(p.numel() for p in model.parameters())
    print(f"wrote {args.out} ({args.arch}, {n / 1e6:.1f}M parameters, {model.embed_dim}-d embeddings)")
    return 0


@optional_flags
@dataclass
class SimilarityArgs:
    """Cosine similarity between image files and text goals (a quick check of a model)."""

    images: tyro.conf.Positional[list[Path]]
    """Image files (PNG/JPEG)."""
    text: list[str]
    """One or more text goals."""
    weights: Model = field(default_factory=ModelSpec)


def similarity(args: SimilarityArgs) -> int:
    import torch

    from .data.base import read_image

    args.weights.check()
    frames = [read_image(path) for path in args.images]  # every PIL mode by its range (16-bit grey scaled)
    model = args.weights.load()
    with torch.inference_mode():
        s = model.similarity(model.encode_image(frames)[:, None], model.encode_text(args.text)[None])
    width = max(len(str(p)) for p in args.images)
    print(f"{'image':<{width}}  " + "  ".join(f"{t[:24]:>24}" for t in args.text))
    for path, row in zip(args.images, s.tolist()):
        print(f"{str(path):<{width}}  " + "  ".join(f"{v:>24.4f}" for v in row))
    return 0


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
    from .data.check import check_dataset

    if args.sample is not None and args.sample < 0:
        raise ValueError(f"--sample must be >= 0; got {args.sample}")
    if args.samples < 0:
        raise ValueError(f"--samples must be >= 0 (0: skip the sampler's speed); got {args.samples}")
    report = check_dataset(args.path, format=args.format, camera=args.read.camera,
                           frame_offset=args.read.frame_offset, samples=args.samples, sample=args.sample,
                           progress=not args.json)
    print(json.dumps(report.to_dict(), indent=2) if args.json else "\n".join(report.lines()))
    return 0 if report.ok else 1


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
    from .training import TrainConfig  # here, not at import: torch is heavy for `liv --help`

    preset_help = tyro.conf.arg(metavar="NAME", help_behavior_hint="(optional)",
                                help="finetune, pretrain, cpu-small or cpu-small-vipl: its settings, under the "
                                     "flags given.")
    from .training import PRESETS, RESUMABLE

    args = dataclasses.make_dataclass("TrainArgs", [
        ("config", tyro.conf.OmitArgPrefixes[optional_flags(TrainConfig)]),
        ("preset", Annotated[Optional[str], preset_help], None)])
    args.__doc__ = (TrainConfig.__doc__ or "") + (
        f" Presets (--preset NAME): {', '.join(PRESETS)}; the flags given override the preset's settings."
        f" --resume RUN continues a run; it may change only --{', --'.join(f.replace('_', '-') for f in RESUMABLE)}"
        " (--steps N extends it to N total steps).")
    return args


def train_command(args, argv: list[str]) -> int:
    """`liv train [--preset finetune|pretrain|cpu-small|cpu-small-vipl] --data D ...`, or
    `liv train --resume RUN [--steps N]`."""
    from .jobs import apply_preset
    from .training import PRESETS, TrainConfig, resume_config, train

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
        from .runs import resume_line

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


def reward(args) -> int:
    from .scoring import reward as reward_job

    summary = reward_job(args)
    for n, v in summary["values"].items():
        print(f"{n:>5} goal: value {v[0]:+.4f} -> {v[-1]:+.4f} over {len(v)} frames, "
              f"summed reward {sum(summary['rewards'][n]):+.4f}")
    print(f"wrote {args.out}/values.csv, values.json, reward_curve.png"
          + (", reward_curve.gif" if args.animate else ""))
    return 0


def eval_reward(args) -> int:
    from .evaluation import format_evaluation
    from .scoring import eval_reward as eval_reward_job

    result = eval_reward_job(args)
    print("\n".join(format_evaluation(result)))
    print(f"wrote {args.out}/metrics.json, curves.json" + (", confusion.png" if "confusion" in result else "")
          + ", curve_*.png")
    return 0


def embed(args) -> int:
    from .scoring import embed as embed_job

    written = embed_job(args)
    print(f"wrote {args.out}/frames.parquet ({written['frames']} x {written['embed_dim']}) and episodes.parquet "
          f"({written['episodes']} x {written['embed_dim']})")
    return 0


def relabel(args) -> int:
    from .relabelling import relabel as relabel_job

    result = relabel_job(args)
    wrote = " and ".join(str(p) for p in (result["file"], result["dataset"]) if p is not None)
    this_run = result["frames_this_run"]
    print(f"wrote {wrote}: {result['transitions']} transitions of {result['episodes']} episodes "
          f"({result['frames']} frames; " + (f"{this_run} relabelled this run, "
                                             f"{this_run / max(result['seconds'], 1e-9):.0f} "
                                             f"frames/s" if this_run < result["frames"] else
                                             f"{this_run / max(result['seconds'], 1e-9):.0f} frames/s") + ")")
    if result["videos"] is not None:
        placed = ", ".join(f"{n} {how}" for how, n in result["videos"].items() if n) or "none"
        print(f"videos of {args.into}: {placed}" + ("" if args.link_videos else " (independent of the source)")
              + f"; next.reward on each episode's last frame: {args.last_frame}")
    return 0


def plan(args) -> int:
    try:
        from .envs.metaworld import select_gl_backend  # noqa: F401 (the sim extra is optional)
    except ImportError as e:
        raise SystemExit(f"liv plan needs the simulation extra: pip install 'open-liv[sim]' ({e})") from None
    from .planning import run_plan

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
        from .planning import warm_start_steps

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


def _bc_train_args():
    """`liv bc train`'s flags: the library's BCConfig (its encoder's as --model ...), the preset it
    starts from, and --resume."""
    from .policy import BCConfig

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
    from .jobs import apply_preset
    from .policy import PRESETS, BCConfig, resume_bc, train_bc

    config = args.config
    given = flags_given(argv, BCConfig, nested={"encoder": ModelSpec}) - {"out"}
    if args.resume:
        if not (config.out / "policy.json").is_file():
            raise FileNotFoundError(f"--resume: {config.out} holds no `liv bc train` run (no policy.json) to continue")
        changes = {k: getattr(config, k) for k in given - {"encoder"}}
        changes |= {k: getattr(config.encoder, k) for k in flags_given(argv, ModelSpec)}  # named by their flags
        if "preset" in flags_given(argv, args):
            changes["preset"] = args.preset  # refused by the resume rule: the run keeps its own settings
        result = resume_bc(config.out, **changes)
    else:
        given |= {"data", "out", "encoder"}  # never a preset's
        result = train_bc(apply_preset(PRESETS[args.preset], {k: getattr(config, k) for k in given}))
    if result["stopped_by"]:
        from .runs import EXIT_CODES, resume_line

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
    """Roll out a `liv bc train` run's checkpoints in MetaWorld on held-out placements (never the demos'),
    each frame rendered at the training size and camera and embedded by the same frozen encoder.
    Success = MetaWorld's flag at any step within --max-steps. Writes RUN/eval.json (per task and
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


def bc_eval(args: BCEvalArgs) -> int:
    from .policy import evaluate_run

    summary = evaluate_run(args.run, episodes_per_task=args.episodes_per_task, max_steps=args.max_steps,
                           checkpoints=args.checkpoints, tasks=args.tasks, workers=args.workers, videos=args.videos,
                           placement_set=args.placement_set)
    steps = sorted(summary["checkpoints"], key=int)
    tasks = summary["tasks"]
    print(f"{'step':>8} " + " ".join(f"{t:>14}" for t in tasks) + f" {'mean':>6}")
    for s in steps:
        c = summary["checkpoints"][s]
        print(f"{s:>8} " + " ".join(f"{c['per_task'][t]['successes']:>7}/{c['per_task'][t]['episodes']:<6}"
                                     for t in tasks) + f" {c['mean_success']:>6.0%}")
    print(f"best step {summary['best']} ({summary['best_mean_success']:.0%}; the best of {len(steps)} evaluated "
          f"checkpoints, an optimistic pick), last step {summary['last']} ({summary['last_mean_success']:.0%})"
          + (f"; rendered vs h264 frame embeddings: mean cosine {summary['h264_cosine']:.4f}"
             if summary["h264_cosine"] is not None else ""))
    filmed = summary.get("videos", [])
    print(f"wrote {args.run}/eval.json, success.png" + (f", videos/ ({len(filmed)} episodes: "
                                                        f"{', '.join(filmed)})" if filmed else ""))
    return 0


@optional_flags
@dataclass
class ReportArgs:
    """A self-contained HTML reward report (open it from disk, offline): the metrics, the goal confusion
    and every episode with a player (frames beside their value curves). Either --eval DIR (an
    eval-reward output, or a quickstart folder: trained vs untrained), or --video V, or --data DS
    --episode N, with a goal."""

    eval: Optional[Path] = None
    """An `liv eval-reward` output folder or a `liv quickstart` folder."""
    data: Optional[Path] = None
    """With --episode: the dataset whose episode to score. With --eval: the dataset, when it is no longer
    where the evaluation recorded it."""
    episode: Optional[int] = None
    """With --data: the episode to score (0-based)."""
    read: Read = field(default_factory=ReadOptions)
    video: Optional[Path] = None
    """An mp4/webm file or a frame folder, scored against --text and/or --goal-image."""
    weights: Model = field(default_factory=ModelSpec)
    text: Optional[str] = None
    """With --video or --episode: the text goal (with --episode and no goal: the episode's instruction)."""
    goal_image: Optional[Path] = None
    """With --video or --episode: the image goal (a PNG/JPEG)."""
    out: Optional[Path] = None
    """The .html file to write (default: DIR/report.html with --eval, V_report.html beside --video,
    report_episode_N.html in the working folder with --episode)."""


def _evaluated_datasets(folder: Path) -> list[Path]:
    """The datasets an evaluation folder (eval-reward's, or a quickstart's eval/<model>/) records it read."""
    found = []
    for metrics in [folder / "metrics.json", *sorted(folder.glob("eval/*/metrics.json"))]:
        try:
            data = json.loads(metrics.read_text()).get("source", {}).get("data")
        except (OSError, ValueError, AttributeError):
            continue
        if data:
            found.append(Path(data))
    return found


def report(args: ReportArgs) -> int:
    from .jobs import OutputError, refuse_inputs, writable_dir
    from .report import report_from_evaluation, report_from_video
    from .scoring import clip_and_goal

    if args.out is not None and args.out.is_dir():
        raise ValueError(f"--out {args.out} is a folder; give the .html file to write")
    if args.out is not None and args.out.suffix.lower() not in (".html", ".htm"):
        raise ValueError(f"--out {args.out}: give an .html file to write (the report is one HTML page)")
    sources = [name for name, given in (("--eval", args.eval), ("--video", args.video),
                                        ("--episode", args.episode)) if given is not None]
    if len(sources) != 1:
        raise ValueError("give one of --eval DIR (an evaluation), --video V or --data DS --episode N (with a goal)"
                         + (f"; got {' and '.join(sources)}" if sources else ""))
    if args.eval is not None:
        if args.text is not None or args.goal_image is not None:
            raise ValueError("--text and --goal-image go with --video or --episode; an evaluation has its own goals")
        if args.read.given():
            raise ValueError("--camera and --frame-offset go with --data --episode; an evaluation records its own")
        out = args.out if args.out is not None else args.eval / "report.html"
        refuse_inputs(out, [args.data, *_evaluated_datasets(args.eval)], "report")
        writable_dir(out.parent)
        path = report_from_evaluation(args.eval, out, data=args.data)
    else:
        args.weights.check()
        if args.out is not None:
            out = args.out
        elif args.video is not None:
            video = args.video.resolve()  # `--video .` has no name of its own
            out = video.with_name(f"{video.stem}_report.html")
        else:
            out = Path(f"report_episode_{args.episode}.html")
        try:
            refuse_inputs(out, [args.video, args.data, args.goal_image], "report")
        except OutputError as e:
            raise OutputError(f"{e}" + ("" if args.out is not None else " (the default --out, in the working folder "
                                        "or beside the video): give --out elsewhere")) from None
        writable_dir(out.parent)
        clip, text, goal = clip_and_goal(args, "report")
        path = report_from_video(args.weights.load(), clip, out, text=text, goal_image=goal,
                                 model_name=args.weights.name(), random_weights=args.weights.random_init())
    print(f"wrote {path} ({path.stat().st_size / 2**20:.1f} MB; open it in a browser, no server needed)")
    return 0


def _demo_config():
    try:
        from .envs.demos import DemoConfig
    except ImportError as e:  # the sim extra is optional
        raise SystemExit(f"liv demos needs the simulation extra: pip install 'open-liv[sim]' ({e})") from None
    return DemoConfig


def demos_metaworld(args) -> int:
    import time

    from .envs.demos import generate
    from .jobs import writable_dir

    args.validate()
    writable_dir(args.out.parent)
    start = time.perf_counter()
    summary = generate(args)
    elapsed = time.perf_counter() - start
    print("\n".join(summary.lines()))
    print(f"wrote {args.out} in {elapsed:.0f} s ({summary.frames / elapsed:.0f} frames/s with physics, rendering "
          f"and encoding)")
    return 0


def quickstart(args) -> int:
    import time

    from .quickstart import format_table, run_quickstart

    _demo_config()  # the MetaWorld extra, or a clear message
    start = time.perf_counter()
    result = run_quickstart(args)
    m = result.metrics
    print(f"\nheld-out split: {m['trained']['episodes']} episodes "
          f"({m['trained']['successful_episodes']} successful) of "
          f"{len(m['config']['tasks'])} tasks; trained {m['train_steps']} steps in {m['train_seconds'] / 60:.1f} min\n")
    print(format_table(m))
    print(f"\n{'continued' if result.resumed else 'finished'} in {(time.perf_counter() - start) / 60:.1f} min "
          f"(stages: " + ", ".join(f"{k} {v:.0f} s" for k, v in result.seconds.items()) + ")")
    print("files: " + ", ".join(str(p) for p in result.files[:4]) + f", {result.out / 'eval'}/<model>/curve_*.png")
    return 0


@dataclass(frozen=True)
class Command:
    """A `liv` subcommand: its one-line summary, and `load()`, which imports its flags' type (the
    library's config or the command's Args) and its handler only when the command is run, so that
    `liv --help` pays for neither torch nor the simulator. `given`: the handler is also told which
    flags were typed (a preset or a resume applies only those)."""

    summary: str
    load: Callable[[], tuple[type, Callable]]
    given: bool = False


def _scoring():
    from . import scoring

    return scoring


def _relabelling():
    from . import relabelling

    return relabelling


def _train_command():
    return _train_args(), train_command


def _plan_command():
    return tyro.conf.OmitArgPrefixes[optional_flags(PlanArgs)], plan


def _bc_train_command():
    return _bc_train_args(), bc_train


def _demos_command():
    return optional_flags(_demo_config()), demos_metaworld


def _quickstart_command():
    from .quickstart import QuickstartConfig

    return optional_flags(QuickstartConfig), quickstart


_COMMANDS: dict[str, Command | dict[str, Command]] = {
    "models": Command("List the model architectures with their input size, embedding width and size.",
                      lambda: (ModelsArgs, models)),
    "convert": Command("Convert foreign weights (LIV model.pt, OpenAI CLIP, open_clip) into a model directory.",
                       lambda: (ConvertArgs, convert)),
    "similarity": Command("Cosine similarity between image files and text goals.",
                          lambda: (SimilarityArgs, similarity)),
    "reward": Command("Values and rewards of a video or a dataset's episode against a text or image goal.",
                      lambda: (_scoring().RewardArgs, reward)),
    "eval-reward": Command("Reward-quality metrics of a model on a dataset: VOC, goal confusion, success AUC.",
                           lambda: (_scoring().EvalRewardArgs, eval_reward)),
    "embed": Command("Per-frame image and per-episode text embeddings of a dataset, as parquet.",
                     lambda: (_scoring().EmbedArgs, embed)),
    "relabel": Command("Per-transition rewards of every frame of a dataset or replay buffer (--out, --into).",
                       lambda: (_relabelling().RelabelArgs, relabel)),
    "report": Command("A self-contained HTML reward report of an evaluation, a video or an episode.",
                      lambda: (ReportArgs, report)),
    "plan": Command("Plan MetaWorld episodes with a reward (CEM/MPPI/random) from a warm start.", _plan_command),
    "train": Command("Train a LIV model (presets: finetune, pretrain, cpu-small, cpu-small-vipl) or resume one.",
                     _train_command, given=True),
    "bc": {"train": Command("Behaviour cloning on frozen embeddings (the paper's LCBC).", _bc_train_command,
                            given=True),
           "eval": Command("Roll out a bc run's checkpoints in MetaWorld on held-out placements.",
                           lambda: (BCEvalArgs, bc_eval))},
    "data": {"check": Command("Validate a dataset: a summary and every problem found.",
                              lambda: (DataCheckArgs, data_check))},
    "demos": {"metaworld": Command("MetaWorld demonstrations (scripted experts and failures) as a LeRobot dataset.",
                                   _demos_command)},
    "quickstart": Command("The main job on a CPU: demos, a tiny LIV trained from scratch, rewards vs untrained.",
                          _quickstart_command),
}


def _usage(commands: dict, prog: str) -> str:
    rows = []
    for name, entry in commands.items():
        if isinstance(entry, dict):
            rows += [(f"{name} {sub}", cmd.summary) for sub, cmd in entry.items()]
        else:
            rows.append((name, entry.summary))
    width = max(len(name) for name, _ in rows)
    return "\n".join([f"usage: {prog} COMMAND [FLAGS]", "", "commands:",
                      *(f"  {name:<{width}}  {summary}" for name, summary in rows), "",
                      f"`{prog} COMMAND --help` shows a command's flags."])


def _resolve(commands: dict, argv: list[str], prog: str) -> tuple[Command, str, list[str]]:
    """The command `argv` names, its full name, and the flags after it; `--help` or nothing shows the
    commands (exit 0), a name that is none of them exits 2."""
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage(commands, prog))
        raise SystemExit(0)
    name, rest = argv[0], argv[1:]
    if name not in commands:
        names = ", ".join(commands)
        print(f"{prog}: unknown command {name!r}; commands: {names} (see `{prog} --help`)", file=sys.stderr)
        raise SystemExit(2)
    entry = commands[name]
    if isinstance(entry, dict):
        return _resolve(entry, rest, f"{prog} {name}")
    return entry, f"{prog} {name}", rest


def _show_library_messages() -> None:
    """The library reports through `logging` (skipped episodes, long texts, fallbacks); show them as `liv: ...`."""
    import logging

    class Stderr(logging.StreamHandler):
        @property
        def stream(self):  # whatever sys.stderr is now (a test's capture, a redirect)
            return sys.stderr

        @stream.setter
        def stream(self, value) -> None:
            pass

    logger = logging.getLogger("open_liv")
    if not logger.handlers:
        handler = Stderr()
        handler.setFormatter(logging.Formatter("liv: %(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `liv` console script."""
    from .data import DatasetError
    from .jobs import SettingError
    from .weights import CheckpointError

    argv = sys.argv[1:] if argv is None else argv
    _show_library_messages()
    try:
        command, prog, command_argv = _resolve(_COMMANDS, argv, "liv")
        kind, handler = command.load()
        args = tyro.cli(kind, args=command_argv, prog=prog)
        return handler(args, command_argv) if command.given else handler(args)
    except SettingError as e:
        print(f"liv: error: {e.with_flags()}", file=sys.stderr)
        return 1
    except (CheckpointError, DatasetError, FileNotFoundError, FileExistsError, ValueError, RuntimeError,
            PermissionError, FloatingPointError) as e:
        print(f"liv: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("liv: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `liv models | head -1`: the reader has gone; the rest of the output has no one to read it
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # and no second error at exit's flush
        return 141
    finally:
        from .jobs import release_folders

        release_folders()


def console() -> int:
    """The console script: `main`, with stdout flushed here, where a reader that has gone is still caught."""
    import os

    status = main()
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    return status


if __name__ == "__main__":
    sys.exit(console())
