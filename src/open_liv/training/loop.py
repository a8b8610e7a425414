"""The training loop: one code path for one process and for N processes under torchrun (DDP).

Checkpoints carry the config, step, optimiser and RNG state; the sampler is a pure function of the
step, so a resumed run continues exactly where it stopped.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import shutil
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn

from .. import objectives, runs
from ..data import LIVSampler, SamplerConfig, frame_roles, open_dataset
from ..data.sampler import check_pairs_fit, sampling_rule
from ..evaluation import evaluate_dataset
from ..jobs import SettingError, SettingFileExists, atomic_write_json, literal, writable_dir
from ..model import LIVModel, create_model, is_model_directory, numerics_path
from ..reward import encode_frames, inference
from ..weights import CheckpointError
from .checkpoints import load_checkpoint, save_checkpoint
from .config import TrainConfig
from .distributed import Dist, any_rank, gather, setup_distributed

log = logging.getLogger(__name__)


def text_ids(texts: list[str], device: torch.device) -> torch.Tensor:
    """Stable ids of captions (the same on every rank) for duplicate masking."""
    return torch.tensor([zlib.crc32(t.encode()) for t in texts], dtype=torch.int64, device=device)


def _temperature(model: LIVModel, config: TrainConfig):
    if config.temperature == "none":
        return None
    if config.temperature == "fixed":
        return config.temperature_value
    return 1.0 / model.clip.logit_scale.exp()


def step_generator(config: TrainConfig, step: int) -> torch.Generator:
    """Negatives' permutations: one generator per step, identical on every rank."""
    return torch.Generator().manual_seed(config.seed * 1_000_003 + step)


def uses_text(config: TrainConfig) -> bool:
    return config.objective == "tcn+clip" or bool(config.weights()[0] or config.weights()[2])


def batch_loss(model: nn.Module, batch: dict, config: TrainConfig, step: int,
               distributed: bool = True) -> objectives.LossTerms:
    """Encode a batch, gather it over ranks (unless `distributed=False`) and apply the objective (fp32)."""
    live = model.module if hasattr(model, "module") else model
    collect = gather if distributed else (lambda x: x)
    frames = batch["frames"]  # (B, K, 3, S, S) uint8, the K frames named by frame_roles
    roles = frame_roles(tcn=config.uses_tcn(), pairs=config.vip_pairs)
    b, k = frames.shape[:2]
    if k != len(roles):
        raise ValueError(f"a batch of {k} frames per sample does not match the objective's frame stack {roles}")
    captions = list(batch["text"])
    unique = sorted(set(captions))  # a batch repeats few task texts: encode each once
    z_image, z_unique = model(frames.flatten(0, 1), unique if uses_text(config) else None)
    e = dict(zip(roles, collect(z_image.view(b, k, -1)).unbind(1)))
    text = None
    if z_unique is not None:
        text = collect(z_unique[torch.tensor([unique.index(c) for c in captions], device=z_unique.device)])
    need_ids = config.mask_duplicate_texts or config.progress_weight
    ids = collect(text_ids(captions, z_image.device)) if need_ids else None
    generator = step_generator(config, step)
    temperature = _temperature(live, config)
    if config.objective == "tcn+clip":
        return objectives.tcn_clip_loss(tcn0=e["tcn0"], tcn1=e["tcn1"], tcn2=e["tcn2"], etext=e["otext"],
                                        text_emb=text, tcn_alpha=config.tcn_alpha,
                                        num_negatives=config.num_negatives or 3, temperature=temperature,
                                        texts=ids, mask_duplicate_texts=config.mask_duplicate_texts,
                                        generator=generator)
    clip_w, vision_w, lang_w = config.weights()
    tcn = {k: e[k] for k in ("tcn0", "tcn1", "tcn2")} if config.tcn_weight else {}
    window = [e["ot"], e["ot1"], *(e[f"ot{k}"] for k in range(2, config.vip_pairs + 1))]
    et, et1 = torch.cat(window[:-1]), torch.cat(window[1:])
    return objectives.liv_loss(e0=e["o0"], eg=e["og"], et=et, et1=et1, etext=e["otext"], text_emb=text,
                               clip_weight=clip_w, vision_weight=vision_w, lang_weight=lang_w, gamma=config.gamma,
                               num_negatives=config.num_negatives, temperature=temperature, texts=ids,
                               mask_duplicate_texts=config.mask_duplicate_texts, generator=generator,
                               tcn_weight=config.tcn_weight, progress_weight=config.progress_weight,
                               progress_temperature=config.progress_temperature, **tcn)


def build_model(config: TrainConfig, device: torch.device, *, load_init: bool = True) -> LIVModel:
    """The model to train: `config.init`'s weights (random with `load_init=False`, for a resume that
    loads its checkpoint next), the temperature and frozen towers as configured, in train mode."""
    torch.manual_seed(config.seed)  # the same initial weights on every rank
    if config.init != "none" and is_model_directory(config.init):
        model = create_model(config.init, precision=config.precision, device=device)
    else:
        if config.init != "none" and Path(config.init).is_dir():
            shown = literal(config.init)
            raise SettingError("{} " + shown + " is a folder but not a model directory (no config.json); for a "
                               "training run pass RUN/final or one of RUN/checkpoints/step_*.pt", "init")
        pretrained = None if config.init == "none" or not load_init else config.init
        try:
            model = create_model(config.arch, pretrained=pretrained, precision=config.precision, device=device,
                                 allow_torchscript=config.allow_torchscript, gamma=config.gamma,
                                 image_size=config.image_size)
        except CheckpointError as e:
            if config.init not in ("liv", "openai"):
                raise
            raise CheckpointError(f"{e}\n--init {config.init} (the default of this preset) needs those weights; "
                                  f"--init none trains from random weights") from e
    model.strict_text = config.strict_text
    # the in-training evaluations see new weights every time: an engine converted or compiled per
    # weights would cost more than it saves
    model.backend = "torch"
    if config.temperature == "learnable":
        with torch.no_grad():
            model.clip.logit_scale.fill_(math.log(1.0 / config.temperature_value))
    else:
        model.clip.logit_scale.requires_grad_(False)  # unused: keep it out of the optimiser
    freeze = "text" if not uses_text(config) else config.freeze  # an unused tower gets no gradient anyway
    if freeze != "none":
        for name, p in model.clip.named_parameters():
            is_image = name.startswith("visual.")
            if (freeze == "image") == is_image and name != "logit_scale":
                p.requires_grad_(False)
    return model.train()


def build_optimizer(model: nn.Module, config: TrainConfig) -> torch.optim.Optimizer:
    """The original's optimiser: Adam with coupled L2 weight decay on every trained parameter."""
    params = [p for p in model.parameters() if p.requires_grad]
    kwargs = dict(lr=config.lr, betas=(0.9, 0.98), eps=1e-6, weight_decay=config.weight_decay)
    try:  # the same update in one fused kernel: 1.25x faster steps for tiny-rn on this CPU
        return torch.optim.Adam(params, fused=True, **kwargs)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, **kwargs)


def open_training_dataset(path: Path, config: TrainConfig):
    """A dataset of the run, its episodes checked against the settings (--vip-pairs) before any work."""
    dataset = open_dataset(path, camera=config.camera, frame_offset=config.frame_offset)
    check_pairs_fit(dataset, sampling_rule(dataset, config.sampling), config.vip_pairs, config.uses_tcn(),
                    config.skip_bad, setting="vip_pairs")
    return dataset


def build_sampler(path: Path, config: TrainConfig, image_size: int, d: Dist, seed: int, *,
                  dataset=None) -> LIVSampler:
    """The run's sampler of the dataset at `path` (or of `dataset`, that dataset opened already)."""
    if dataset is None:
        dataset = open_training_dataset(path, config)
    sampler_config = SamplerConfig(image_size=image_size, sampling=config.sampling, text_alpha=config.text_alpha,
                                   tcn=config.uses_tcn(), pairs=config.vip_pairs, augment=config.augment, seed=seed,
                                   skip_bad=config.skip_bad, cache_mb=config.cache_mb)
    return LIVSampler(dataset, sampler_config, rank=d.rank, world_size=d.world)


@torch.no_grad()
def held_out_loss(model: LIVModel, batches: list[dict], config: TrainConfig, step: int) -> dict[str, float]:
    """The objective on fixed held-out batches, in eval mode (BatchNorm running statistics)."""
    was_training = model.training
    model.eval()
    totals: dict[str, float] = {}
    for batch in batches:
        for k, v in batch_loss(model, batch, config, step, distributed=False).metrics().items():
            totals[f"eval/{k}"] = totals.get(f"eval/{k}", 0.0) + v / len(batches)
    model.train(was_training)
    return totals


def reward_values(model: LIVModel, sampler: LIVSampler, episodes: int) -> list[dict]:
    """Per-frame S(frame, text) and S(frame, last frame) of the first held-out episodes."""
    out = []
    dataset = sampler.dataset
    for index in sampler.good[:episodes]:
        ep = dataset.episodes[index]
        z = encode_frames(model, dataset.read_frames(index, range(ep.length)))
        with inference(model):
            text = model.encode_text([ep.text])
            out.append({"episode": index, "text": ep.text, "value_text": model.similarity(z, text).tolist(),
                        "value_image": model.similarity(z, z[-1:]).tolist()})
    return out


REWARD_METRICS = ("voc_text", "voc_image", "goal_accuracy", "correct_minus_random", "success_auc")


def reward_evaluation(dataset) -> runs.Evaluate:
    """The periodic evaluation `--eval-metrics` asks for: `liv eval-reward`'s scalar metrics of the
    model on the held-out `dataset`."""
    def evaluate(model: LIVModel, step: int) -> dict[str, float]:
        result = evaluate_dataset(model, dataset, progress=False)
        return {k: float(result[k]) for k in REWARD_METRICS if result.get(k) is not None}

    return evaluate


@dataclass
class TrainResult:
    run: Path
    step: int
    final: Path | None
    skipped_nonfinite: int = 0
    metrics: dict = field(default_factory=dict)
    out_of_time: bool = False
    """Stopped by --minutes before --steps."""
    seconds: float = 0.0
    """Training wall time in all (resumes included)."""
    stopped_by: str | None = None
    """"SIGINT" (Ctrl-C) or "SIGTERM" when a signal stopped it: checkpointed at `step`, no final/;
    resume to continue."""

    @property
    def interrupted(self) -> bool:
        return self.stopped_by is not None

    @property
    def exit_code(self) -> int:
        """What `liv train` exits with: 0, or 130 / 143 after Ctrl-C / SIGTERM."""
        return runs.EXIT_CODES.get(self.stopped_by or "", 0)


RUN_FORMAT = "open_liv-run"
_RUN_KEYS = {"objective", "steps", "batch_size", "data"}  # what config.json of runs before RUN_FORMAT holds


def budgeted_total(steps: int, step: int, start_step: int, seconds: float, budget: float | None) -> int:
    """The step a run will stop at, for its progress bar (whose ETA follows): `steps`, or fewer where its
    time `budget` (seconds left at `start_step`) ends first at this run's rate so far (`seconds` for the
    steps since `start_step`)."""
    if budget is None or step <= start_step or seconds <= 0:
        return steps
    left = max(budget - seconds, 0.0) * (step - start_step) / seconds  # the steps the rest of the budget buys
    return min(steps, step + math.ceil(left))


def is_run_folder(folder: Path) -> bool:
    """True when `folder` was written by `train` (its config.json says so, or it holds checkpoints)."""
    if runs.checkpoint_paths(folder):
        return True
    try:
        config = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(config, dict) and (config.get("format") == RUN_FORMAT or _RUN_KEYS <= set(config))


def check_new_run_folder(run: Path) -> None:
    """A new run goes into a missing or empty folder, or one of ours that never reached a checkpoint."""
    shown = literal(run)
    if run.exists() and not run.is_dir():
        raise SettingFileExists("{} " + shown + " is a file; pick a folder", "out")
    if runs.checkpoint_paths(run) or (run / "final").exists():
        raise SettingFileExists("{} " + shown + " already holds a run; continue it with {} " + shown + ", or pick "
                                "another {}", "out", "resume", "out")
    entries = sorted(p.name for p in run.iterdir() if not p.name.startswith(".")) if run.is_dir() else []
    if entries and not is_run_folder(run):
        listed = literal(", ".join(entries[:5]))
        raise SettingFileExists("{} " + shown + " is not empty and is not a training run (" + listed + "); a run "
                                "writes config.json, checkpoints/ and final/ there: pick a new or empty folder",
                                "out")


def train(config: TrainConfig, *, evaluate: runs.Evaluate | None = None) -> TrainResult:
    """Train as `config` says (resuming `config.resume` when set); returns where things went. The run
    folder is locked for the run's life: a second writer is refused at once. Ctrl-C or SIGTERM stops
    it after the current step with a checkpoint (`TrainResult.stopped_by`). `evaluate(model, step)`:
    the metrics logged at each --eval-every (default with --eval-metrics: `reward_evaluation` of
    --eval-data)."""
    with contextlib.ExitStack() as hold:
        return _train(config, hold, evaluate)


def _train(config: TrainConfig, hold: contextlib.ExitStack, evaluate: runs.Evaluate | None) -> TrainResult:
    d = setup_distributed()
    start_step, state = 0, None
    if config.resume is not None:
        state = load_checkpoint(config.resume)
        start_step = int(state["step"])
    config.validate()
    run = config.out
    if d.main and not (run.exists() and not run.is_dir()):
        hold.enter_context(runs.claimed_run(run, "train", own_files=("config.json", runs.CHECKPOINTS),
                                            check_new=check_new_run_folder if state is None else None,
                                            inputs=(config.data, config.eval_data,
                                                    None if config.init in ("none", "liv", "openai") else config.init)))
    elif state is None:
        check_new_run_folder(run)
    if d.main:
        writable_dir(run)
    dataset = open_training_dataset(config.data, config)  # its episodes checked before the model is built
    eval_dataset = (open_training_dataset(config.eval_data, config) if config.eval_data is not None and d.main
                    else None)
    device = torch.device(f"cuda:{d.local_rank}" if torch.cuda.is_available() else "cpu")
    model = build_model(config, device, load_init=state is None)
    if d.main:  # one line, so that two machines' runs can be told apart
        log.info("training: %s, %d threads", numerics_path(device, model.autocast_dtype()), torch.get_num_threads())
    if state is not None:
        model.clip.load_state_dict(state["model"])
    optimizer = build_optimizer(model, config)
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["rng"])
    sampler = build_sampler(config.data, config, model.image_size, d, config.seed, dataset=dataset)
    sampler.resume(start_step, config.batch_size)
    loader = torch.utils.data.DataLoader(sampler, batch_size=config.batch_size, num_workers=config.workers,
                                         persistent_workers=config.workers > 0)
    wrapped: nn.Module = model
    if d.world > 1:
        if config.sync_batchnorm:
            if device.type != "cuda":
                raise SettingError("{} needs CUDA (PyTorch has no CPU SyncBatchNorm)", "sync_batchnorm")
            wrapped = nn.SyncBatchNorm.convert_sync_batchnorm(wrapped)
        wrapped = nn.parallel.DistributedDataParallel(wrapped, device_ids=[d.local_rank] if device.type == "cuda"
                                                      else None)
    eval_batches, curve_sampler = [], None
    if config.eval_data is not None and d.main:
        curve_sampler = build_sampler(config.eval_data, config, model.image_size, Dist(), config.seed + 1,
                                      dataset=eval_dataset)
        stream = iter(curve_sampler)
        eval_batches = [torch.utils.data.default_collate([next(stream) for _ in range(config.batch_size)])
                        for _ in range(config.eval_batches)]

    if d.main:
        if state is None:  # a fresh run in a folder of ours without checkpoints: drop its old records
            for name in ("metrics.jsonl", "tensorboard", "curves", "best"):  # (a link: removed, not followed)
                old = run / name
                shutil.rmtree(old) if old.is_dir() and not old.is_symlink() else old.unlink(missing_ok=True)
        else:
            runs.truncate_metrics(run / runs.METRICS, start_step)
        atomic_write_json(run / "config.json", {"format": RUN_FORMAT, **config.to_dict()})
    if evaluate is None and config.eval_metrics and curve_sampler is not None:
        evaluate = reward_evaluation(curve_sampler.dataset)
    logger = runs.MetricsLog(run, enabled=d.main, tensorboard="tensorboard")
    counters = dict(state["counters"]) if state is not None else {"nonfinite": 0}
    counters.setdefault("train_seconds", 0.0)
    budget = None if config.minutes is None else 60.0 * config.minutes
    seconds_before, loop_start = counters["train_seconds"], time.perf_counter()
    out_of_time = budget is not None and seconds_before >= budget  # a resumed run that had used its budget
    in_a_row = 0
    bar = runs.progress_bar(config.steps, start_step, "train", enabled=d.main and config.progress)
    step, last_metrics, interrupted = start_step, {}, False
    window_start, window_samples = time.perf_counter(), 0
    batches = iter(loader)
    stop = hold.enter_context(runs.Stop())
    try:
        while step < config.steps and not out_of_time and not interrupted:
            batch = next(batches)
            terms = batch_loss(wrapped, batch, config, step)
            if not torch.isfinite(terms.total):
                counters["nonfinite"] += 1
                in_a_row += 1
                optimizer.zero_grad(set_to_none=True)
                if d.main:
                    bar.write(f"step {step}: non-finite loss ({terms.metrics()}); step skipped "
                              f"({counters['nonfinite']} so far)")
                if in_a_row >= config.max_nonfinite:
                    raise RuntimeError(f"{in_a_row} non-finite losses in a row at step {step}; stopping. "
                                       f"Try a lower --lr, --precision fp32, or check the data with liv data check")
                step += 1
                continue
            in_a_row = 0
            optimizer.zero_grad(set_to_none=True)
            terms.total.backward()
            optimizer.step()
            step += 1
            window_samples += len(batch["text"]) * d.world
            counters["train_seconds"] = seconds_before + time.perf_counter() - loop_start
            out_of_time = budget is not None and any_rank(counters["train_seconds"] >= budget, d)
            interrupted = any_rank(stop.requested is not None, d)
            last = step == config.steps or out_of_time
            if step % config.log_every == 0 or last:
                elapsed = time.perf_counter() - window_start
                last_metrics = {**terms.metrics(), "perf/samples_per_s": window_samples / max(elapsed, 1e-9),
                                "lr": optimizer.param_groups[0]["lr"], "nonfinite": counters["nonfinite"]}
                if config.temperature == "learnable":
                    last_metrics["temperature"] = float(1.0 / model.clip.logit_scale.detach().exp())
                logger.log(step, last_metrics)
                window_start, window_samples = time.perf_counter(), 0
            if d.main:
                bar.total = budgeted_total(config.steps, step, start_step, counters["train_seconds"] - seconds_before,
                                           None if budget is None else budget - seconds_before)
                bar.update(1)
                bar.set_postfix(loss=f"{terms.total.item():.3f}",
                                sps=f"{last_metrics.get('perf/samples_per_s', 0):.1f}", refresh=False)
            if eval_batches and (step % config.eval_every == 0 or last):
                logger.log(step, held_out_loss(model, eval_batches, config, step))
                curves = reward_values(model, curve_sampler, config.curve_episodes)
                (run / "curves").mkdir(exist_ok=True)
                atomic_write_json(run / "curves" / f"step_{step:08d}.json", curves, indent=None)
                if evaluate is not None:
                    scores = evaluate(model, step)
                    logger.log(step, {f"eval/{k}": v for k, v in scores.items()})
                    score = scores.get(config.best_metric)
                    if score is not None and math.isfinite(score) and score > counters.get("best", -math.inf):
                        counters["best"], counters["best_step"] = score, step
                        model.save_pretrained(run / "best")
                        atomic_write_json(run / "best" / "eval.json", {"step": step, **scores}, indent=None)
            if d.main and (step % config.checkpoint_every == 0 or last or interrupted):
                save_checkpoint(run, model, optimizer, config, step, counters)
            if interrupted:
                if d.main:
                    bar.write(f"stopped by {stop.requested or 'a signal on another rank'}: checkpoint of step "
                              f"{step} written to {run / runs.CHECKPOINTS}")
                break
            if out_of_time:
                if d.main:
                    bar.write(f"time budget of {config.minutes:g} min reached at step {step} of {config.steps}")
                break
    finally:
        bar.close()
        logger.close()
    final = None
    if d.main and not interrupted:
        final = model.save_pretrained(run / "final")
    if d.world > 1:
        dist.barrier()
    return TrainResult(run, step, final, counters["nonfinite"], last_metrics, out_of_time,
                       counters["train_seconds"], (stop.requested or "SIGTERM") if interrupted else None)
