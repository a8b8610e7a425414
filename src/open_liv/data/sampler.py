"""The LIV sampler (Algorithm 1 and the original `LIVBuffer`) as a sharded torch IterableDataset.

A sample is five frames of one episode in the order [o0, og, ot, ot1, otext] (plus three sorted,
distinct frames t0 < t1 < t2 for TCN when asked), brought to the model's input size as its
preprocessing does, the episode's text and the reward −1.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Iterator, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import IterableDataset, get_worker_info

from ..jobs import SettingError, literal
from ..transforms import resize_shorter_and_crop
from .base import DatasetError, VideoDataset

log = logging.getLogger(__name__)

STACK_ORDER = ("o0", "og", "ot", "ot1", "otext")
TCN_ORDER = ("tcn0", "tcn1", "tcn2")


def frame_roles(tcn: bool = False, pairs: int = 1) -> tuple[str, ...]:
    """The names of a sample's frames, in the order of its `frames` stack (the losses take them by name):
    with `pairs` = m > 1, frames t+2 ... t+m follow the text frame as ot2 ... otm."""
    extra = tuple(f"ot{k}" for k in range(2, pairs + 1))
    return STACK_ORDER + extra + (TCN_ORDER if tcn else ())
Sampling = Literal["auto", "episode", "subclip"]
Augment = Literal["none", "rctraj", "metaworld"]
# Formats whose episodes are clips around one narrated action: the original drew sub-clips there
# (EPIC-KITCHENS only; its LIV-manifest `realrobot` configs take whole episodes).
CLIP_FORMATS = ("epic-kitchens",)


def draw_indices(n: int, rule: str, rng: np.random.Generator, text_alpha: float = 0.95,
                 pairs: int = 1) -> np.ndarray:
    """Frame indices [o0, og, ot, ot1, otext] of one sample from an episode of `n` frames, then
    [ot2, ..., otm] with `pairs` = m > 1 (frames t+2 ... t+m: m consecutive transitions).

    `subclip` (EPIC-style clips): start ∈ [0, n−m−2], goal ∈ [start+m, n−1], t ∈ [start, goal−m],
    t1 = t+1, text frame ∈ [⌊text_alpha·n⌋−1, n−1] (m = 1: the original's rule, draw for draw).
    `episode`: start = 0, goal = text frame = n−1, t ∈ [0, n−1−m], t1 = t+1.
    """
    if pairs < 1:
        raise ValueError(f"pairs must be >= 1; got {pairs}")
    window = np.arange(2, pairs + 1)
    if rule == "subclip":
        if n < pairs + 2:
            raise ValueError(f"sub-clip sampling with {pairs} transition(s) needs at least {pairs + 2} frames; got {n}")
        start = int(rng.integers(0, n - 1 - pairs))
        goal = int(rng.integers(start + pairs, n))
        t = int(rng.integers(start, goal - pairs + 1))
        text = int(rng.integers(max(math.floor(text_alpha * n) - 1, 0), n))
        return np.array([start, goal, t, t + 1, text, *(t + window)])
    if rule == "episode":
        if n < pairs + 1:
            raise ValueError(f"whole-episode sampling with {pairs} transition(s) needs at least {pairs + 1} frames; "
                             f"got {n}")
        t = int(rng.integers(0, n - pairs))
        return np.array([0, n - 1, t, t + 1, n - 1, *(t + window)])
    raise ValueError(f"unknown sampling rule {rule!r} (episode, subclip)")


def frames_needed(rule: str, pairs: int = 1, tcn: bool = False) -> int:
    """The fewest frames an episode needs for one sample (`draw_indices`, and `draw_tcn_indices` with `tcn`)."""
    return max(pairs + 2 if rule == "subclip" else pairs + 1, 3 if tcn else 0)


def sampling_rule(dataset: VideoDataset, sampling: str) -> str:
    """`sampling` with auto resolved: sub-clips for the clip formats (EPIC-KITCHENS), whole episodes otherwise."""
    if sampling == "auto":
        return "subclip" if dataset.format in CLIP_FORMATS else "episode"
    return sampling


def check_pairs_fit(dataset: VideoDataset, rule: str, pairs: int, tcn: bool = False, skip_bad: bool = False, *,
                    setting: str = "pairs", skip_setting: str = "skip_bad") -> None:
    """Refuse `pairs` transitions per sample that the dataset's healthy episodes are too short for (those
    long enough for one transition), with one SettingError naming `setting`, the frames it needs, the
    shortest episode and the largest value that fits. With `skip_bad` the shorter ones may be skipped,
    unless no episode is left."""
    need = frames_needed(rule, pairs, tcn)
    broken = {p.episode for p in dataset.problems if p.episode is not None}
    healthy = [ep for ep in dataset.episodes if ep.index not in broken and ep.length >= frames_needed(rule, 1, tcn)]
    short = [ep for ep in healthy if ep.length < need]
    fit = len(healthy) - len(short)
    if not short or (skip_bad and fit):
        return
    shortest = min(short, key=lambda ep: ep.length)
    most = shortest.length - (frames_needed(rule, pairs) - pairs)  # the pairs the shortest episode holds
    what = "sub-clips" if rule == "subclip" else "episodes"
    count = f"{len(short)} of {len(healthy)} episodes are shorter" if fit else "no episode is that long"
    raise SettingError("{} " + str(pairs) + f" needs {what} of at least {need} frames ({rule} sampling); in "
                       + literal(dataset.root) + f" the shortest, episode {shortest.index} (" + literal(shortest.source)
                       + f"), has {shortest.length} frames ({count}): lower " + "{}" + f" to at most {most}"
                       + (" or skip the shorter ones with {}" if fit else ""), setting, setting,
                       *([skip_setting] if fit else []))


def draw_tcn_indices(n: int, rng: np.random.Generator) -> np.ndarray:
    """Three sorted, distinct frames t0 < t1 < t2 of an episode (R3M's time-contrastive triplet)."""
    if n < 3:
        raise ValueError(f"TCN needs at least 3 frames; got {n}")
    return np.sort(rng.choice(n, size=3, replace=False))


def _random_resized_crop_box(h: int, w: int, rng: np.random.Generator, scale=(0.2, 1.0),
                             ratio=(3 / 4, 4 / 3)) -> tuple[int, int, int, int]:
    """torchvision's RandomResizedCrop box (top, left, height, width), drawn from `rng`."""
    area = h * w
    log_ratio = (math.log(ratio[0]), math.log(ratio[1]))
    for _ in range(10):
        target = area * rng.uniform(*scale)
        aspect = math.exp(rng.uniform(*log_ratio))
        cw, ch = int(round(math.sqrt(target * aspect))), int(round(math.sqrt(target / aspect)))
        if 0 < cw <= w and 0 < ch <= h:
            return int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1)), ch, cw
    in_ratio = w / h
    if in_ratio < ratio[0]:
        cw, ch = w, int(round(w / ratio[0]))
    elif in_ratio > ratio[1]:
        ch, cw = h, int(round(h * ratio[1]))
    else:
        cw, ch = w, h
    return (h - ch) // 2, (w - cw) // 2, ch, cw


def _metaworld_augment(frame: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """The original's ColorJitter(0.02 each) + RandomAffine(20°, translate 0.1, scale 0.9–1.1)."""
    import torchvision.transforms.v2.functional as TF

    ops = [lambda x, f=rng.uniform(0.98, 1.02): TF.adjust_brightness(x, f),
           lambda x, f=rng.uniform(0.98, 1.02): TF.adjust_contrast(x, f),
           lambda x, f=rng.uniform(0.98, 1.02): TF.adjust_saturation(x, f),
           lambda x, f=rng.uniform(-0.02, 0.02): TF.adjust_hue(x, f)]
    for k in rng.permutation(4):
        frame = ops[k](frame)
    h, w = frame.shape[-2:]
    translate = [int(round(rng.uniform(-0.1, 0.1) * w)), int(round(rng.uniform(-0.1, 0.1) * h))]
    return TF.affine(frame, angle=float(rng.uniform(-20, 20)), translate=translate,
                     scale=float(rng.uniform(0.9, 1.1)), shear=[0.0, 0.0])


def prepare_frames(frames: np.ndarray, size: int, augment: str, rng: np.random.Generator) -> torch.Tensor:
    """uint8 (K,H,W,3) frames to uint8 (K,3,size,size): augmentation, then the model's resize + crop."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).contiguous()  # planar: 2x faster resize
    if augment == "rctraj":  # one crop box shared by all frames of the sample
        top, left, h, w = _random_resized_crop_box(x.shape[-2], x.shape[-1], rng)
        crop = x[..., top:top + h, left:left + w].float()
        x = F.interpolate(crop, size=(size, size), mode="bilinear", align_corners=False, antialias=False)
        return x.round_().clamp_(0, 255).to(torch.uint8)
    if augment == "metaworld":
        x = torch.stack([_metaworld_augment(f, rng) for f in x])
    elif augment != "none":
        raise ValueError(f"unknown augmentation {augment!r} (none, rctraj, metaworld)")
    if x.shape[-2:] == (size, size):
        return x.contiguous()
    resized = resize_shorter_and_crop(x.float(), size)
    return resized.round_().clamp_(0, 255).to(torch.uint8).contiguous()


@dataclass
class SamplerConfig:
    """How samples are drawn."""

    image_size: int = 224
    """Output frame size (the model's input size)."""
    sampling: Sampling = "auto"
    """`episode` (start = 0, goal = last frame), `subclip` (the EPIC rule) or `auto` (subclip for
    EPIC-KITCHENS, episode for every other format, LIV manifests included: the original's behaviour)."""
    text_alpha: float = 0.95
    """Sub-clips draw the text frame from the last (1 − text_alpha) of the episode."""
    tcn: bool = False
    """Also draw three sorted, distinct frames t0 < t1 < t2 (for TCN objectives)."""
    pairs: int = 1
    """Consecutive transitions per sample: frames t ... t+pairs (see `draw_indices`)."""
    augment: Augment = "none"
    """`rctraj` (one RandomResizedCrop for all frames), `metaworld` (jitter + affine per frame), `none`."""
    seed: int = 0
    skip_bad: bool = False
    """Skip (count and report) broken episodes instead of raising."""
    cache_mb: int = 0
    """Keep each episode's decoded frames in memory when all of this stream's episodes fit in this
    many MiB (0: off). Frames are then decoded once per run instead of once per sample."""


class LIVSampler(IterableDataset):
    """An endless stream of LIV samples, sharded by DataLoader worker and DDP rank.

    Stream s of S (S = world_size × num_workers) owns episodes s, s+S, s+2S, ... and visits them in
    a fresh random order each epoch, so no two streams repeat each other; with fewer episodes than
    streams every stream draws from all episodes with its own seed. `resume(step, batch_size)`
    continues a stream exactly where a run stopped.
    """

    def __init__(self, dataset: VideoDataset, config: SamplerConfig | None = None, *,
                 rank: int | None = None, world_size: int | None = None):
        self.dataset = dataset
        self.config = config or SamplerConfig()
        self.rule = sampling_rule(dataset, self.config.sampling)
        self.rank, self.world_size = rank, world_size
        self.skipped: dict[int, str] = {}
        pairs, tcn = self.config.pairs, self.config.tcn
        need, base = frames_needed(self.rule, pairs, tcn), frames_needed(self.rule, 1, tcn)
        bad = {p.episode: str(p) for p in dataset.problems if p.episode is not None}
        for ep in dataset.episodes:
            if ep.length < need and ep.index not in bad:
                bad[ep.index] = (f"episode {ep.index}: {ep.source}: {ep.length} frames, too short for {pairs} "
                                 f"transitions per sample (needs {need})" if ep.length >= base else
                                 f"episode {ep.index}: {ep.source}: {ep.length} frames, the sampler needs {need}")
        check_pairs_fit(dataset, self.rule, pairs, tcn, self.config.skip_bad)  # healthy, only too short for pairs
        if bad and not self.config.skip_bad:
            shown = "\n  ".join(list(bad.values())[:5])
            raise DatasetError(f"{dataset.root}: {len(bad)} broken episode(s) (skip them with --skip-bad, in "
                               f"Python skip_bad=True; `liv data check` lists all):\n  {shown}")
        for ep, why in bad.items():
            self._skip(ep, why)
        self.good = [ep.index for ep in dataset.episodes if ep.index not in self.skipped]
        if not self.good:
            raise DatasetError(f"{dataset.root}: no usable episodes")
        self._cache: dict[int, torch.Tensor] | None = None  # decided on the first sample of a stream

    @property
    def roles(self) -> tuple[str, ...]:
        """The names of the frames of a sample's `frames` stack, in order."""
        return frame_roles(self.config.tcn, self.config.pairs)

    def _skip(self, episode: int, why: str) -> None:
        if episode not in self.skipped:
            self.skipped[episode] = why
            log.warning("skipping %s (%d skipped so far)", why, len(self.skipped))

    def stream(self) -> tuple[int, int]:
        """(this stream's id, number of streams) from the DataLoader worker and the DDP rank."""
        worker_id, workers = self._worker()
        rank, world = self.rank, self.world_size
        if rank is None or world is None:
            dist = torch.distributed
            rank, world = ((dist.get_rank(), dist.get_world_size()) if dist.is_available() and dist.is_initialized()
                           else (0, 1))
        return rank * workers + worker_id, world * workers

    def shard(self, stream: int, streams: int) -> list[int]:
        """Episodes owned by one stream."""
        return self.good[stream::streams] if len(self.good) >= streams else list(self.good)

    def _cached_episode(self, episode: int) -> torch.Tensor:
        """All frames of `episode`, decoded once and brought to the model's size (no augmentation)."""
        frames = self._cache.get(episode)
        if frames is None:
            n = self.dataset.episodes[episode].length
            frames = torch.cat([prepare_frames(self.dataset.read_frames(episode, range(i, min(i + 256, n))),
                                               self.config.image_size, "none", None) for i in range(0, n, 256)])
            self._cache[episode] = frames
        return frames

    def _plan_cache(self, episodes: list[int]) -> None:
        """Turn the cache on when every episode of the stream fits in `cache_mb` (estimated from one frame)."""
        self._cache = None
        if self.config.cache_mb <= 0 or self.config.augment != "none" or not episodes:
            return
        frame = prepare_frames(self.dataset.read_frames(episodes[0], [0]), self.config.image_size, "none", None)
        need = frame.numel() * sum(self.dataset.episodes[e].length for e in episodes)
        if need <= self.config.cache_mb * 2**20:
            self._cache = {}
        else:
            log.info("frame cache off: %d MiB of frames > cache_mb %d", need >> 20, self.config.cache_mb)

    def sample(self, episode: int, rng: np.random.Generator) -> dict:
        """One sample of `episode` (raises DatasetError if its frames cannot be read)."""
        n = self.dataset.episodes[episode].length
        idx = draw_indices(n, self.rule, rng, self.config.text_alpha, self.config.pairs)
        if self.config.tcn:
            idx = np.concatenate([idx, draw_tcn_indices(n, rng)])
        if self._cache is not None:
            frames = self._cached_episode(episode)[torch.from_numpy(idx)]
        else:
            frames = prepare_frames(self.dataset.read_frames(episode, idx),  # each distinct frame decoded once
                                    self.config.image_size, self.config.augment, rng)
        return {
            "frames": frames,
            "text": self.dataset.text_at(episode, int(idx[4])),
            "episode": episode,
            "indices": torch.from_numpy(idx.astype(np.int64)),
            "reward": torch.tensor(-1.0),
        }

    def resume(self, step: int, batch_size: int) -> None:
        """Continue as if `step` batches of `batch_size` had been drawn (DataLoader workers deal batches
        round-robin, so worker w of W has produced the batches w, w+W, ... before `step`)."""
        self._resume = (int(step), int(batch_size))

    def _worker(self) -> tuple[int, int]:
        """(worker role, workers). A resumed loader's first batch comes from worker 0 again, so worker
        w takes the role of the worker that would have dealt batch `step + w`."""
        worker = get_worker_info()
        worker_id, workers = (worker.id, worker.num_workers) if worker else (0, 1)
        step = getattr(self, "_resume", (0, 0))[0]
        return (worker_id + step) % workers, workers

    def _consumed(self) -> int:
        step, batch_size = getattr(self, "_resume", (0, 0))
        role, workers = self._worker()
        return len(range(role, step, workers)) * batch_size

    def __iter__(self) -> Iterator[dict]:
        # Sample k of a stream is a pure function of (seed, stream, k): resuming needs only k.
        stream, streams = self.stream()
        episodes = self.shard(stream, streams)
        self._plan_cache(episodes)
        k = self._consumed()
        while episodes:
            epoch, position = divmod(k, len(episodes))
            order = np.random.default_rng([self.config.seed, stream, streams, epoch,
                                           len(episodes)]).permutation(episodes)
            episode = int(order[position])
            rng = np.random.default_rng([self.config.seed, stream, streams, k, 1 << 20])
            k += 1
            try:
                yield self.sample(episode, rng)
            except DatasetError as e:
                if not self.config.skip_bad:
                    raise
                self._skip(episode, str(e))
                episodes = [ep for ep in episodes if ep != episode]
        raise DatasetError(f"{self.dataset.root}: every episode of stream {stream} failed to decode")
