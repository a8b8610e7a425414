"""LIV objectives: pure functions of embeddings (VIP, InfoNCE, LIV, TCN, TCN+CLIP).

Every loss casts its inputs to fp32 first: under bf16, V = 50·S moves in steps of 0.25, which would
erase V(t) − γ·V(t+1). Log-mean-exp terms use `logsumexp`, so nothing overflows.
"""

from __future__ import annotations

import contextlib
import functools
import math
from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["vip_loss", "infonce_loss", "progress_loss", "liv_loss", "tcn_loss", "tcn_clip_loss", "LossTerms",
           "value"]


def _full_precision(fn):
    """Run `fn` with autocast off, so matmuls and norms stay fp32 inside a bf16 autocast region."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with contextlib.ExitStack() as stack:
            stack.enter_context(torch.autocast("cpu", enabled=False))
            if torch.cuda.is_available():
                stack.enter_context(torch.autocast("cuda", enabled=False))
            return fn(*args, **kwargs)

    return wrapper


@_full_precision
def value(a: Tensor, g: Tensor, gamma: float) -> Tensor:
    """V(a, g) = cos(a, g) / (1 − γ), row by row."""
    return F.cosine_similarity(a.float(), g.float(), dim=-1) / (1.0 - gamma)


def _log_mean_exp(x: Tensor) -> Tensor:
    return torch.logsumexp(x, dim=0) - math.log(x.numel())


def _check_batch(name_to_tensor: dict[str, Tensor]) -> int:
    shapes = {k: tuple(v.shape) for k, v in name_to_tensor.items()}
    first = next(iter(shapes.values()))
    if len(first) != 2 or any(s != first for s in shapes.values()):
        raise ValueError(f"embeddings must all be (B, D) of one shape; got {shapes}")
    if first[0] == 0:
        raise ValueError("empty batch")
    return first[0]


def _permutations(n: int, k: int, generator: torch.Generator | None, device: torch.device) -> list[Tensor]:
    gen_device = generator.device if generator is not None else "cpu"
    return [torch.randperm(n, generator=generator, device=gen_device).to(device) for _ in range(k)]


@_full_precision
def vip_loss(
    *,
    e0: Tensor,
    eg: Tensor,
    et: Tensor,
    et1: Tensor,
    gamma: float = 0.98,
    num_negatives: int = 0,
    reward: float | Tensor = -1.0,
    generator: torch.Generator | None = None,
) -> Tensor:
    """The VIP loss (original `Trainer.compute_vip_loss`), r = −1 per transition by default.

    Embeddings of the start frame `e0`, the goal `eg`, a frame `et` and its successor `et1` (keywords,
    named as the sampler's frame stack o0, og, ot, ot1).

    L = (1−γ)·mean(−V(e0,eg)) + log mean exp(V(et,eg) − γ·V(et1,eg) − r). With `num_negatives`
    = k, one more log-mean-exp term over the k·B pairs given by k random permutations of (et, et1)
    across the batch, against the unpermuted goals.
    """
    batch = _check_batch({"e0": e0, "et": et, "et1": et1, "eg": eg})
    if num_negatives < 0:
        raise ValueError(f"num_negatives must be >= 0; got {num_negatives}")
    e0, et, et1, eg = e0.float(), et.float(), et1.float(), eg.float()
    r = torch.as_tensor(reward, dtype=torch.float32, device=e0.device).expand(batch)
    loss = (1.0 - gamma) * (-value(e0, eg, gamma)).mean()
    loss = loss + _log_mean_exp(value(et, eg, gamma) - gamma * value(et1, eg, gamma) - r)
    if num_negatives > 0:
        idx = torch.cat(_permutations(batch, num_negatives, generator, e0.device))
        goals, rewards = eg.repeat(num_negatives, 1), r.repeat(num_negatives)
        negatives = value(et[idx], goals, gamma) - gamma * value(et1[idx], goals, gamma) - rewards
        loss = loss + _log_mean_exp(negatives)
    return loss


def _text_ids(texts: Sequence[str] | Tensor, batch: int, device: torch.device) -> Tensor:
    if isinstance(texts, Tensor):
        ids = texts.to(device)
    else:
        index: dict[str, int] = {}
        ids = torch.tensor([index.setdefault(t, len(index)) for t in texts], device=device)
    if ids.shape != (batch,):
        raise ValueError(f"texts must have one entry per sample ({batch}); got {tuple(ids.shape)}")
    return ids


@_full_precision
def infonce_loss(
    image_emb: Tensor,
    text_emb: Tensor,
    *,
    temperature: float | Tensor | None = None,
    texts: Sequence[str] | Tensor | None = None,
    mask_duplicate_texts: bool = False,
) -> Tensor:
    """Symmetric InfoNCE between L2-normalised image and text embeddings (original `compute_clip_loss`).

    Logits are cosines with no temperature by default (the original); `temperature` divides them
    (a tensor, e.g. `1 / logit_scale.exp()`, makes it learnable). With `mask_duplicate_texts`,
    samples whose caption (`texts`: strings or ids) equals the positive's are not negatives.
    """
    batch = _check_batch({"image_emb": image_emb, "text_emb": text_emb})
    a = F.normalize(image_emb.float(), dim=-1)
    b = F.normalize(text_emb.float(), dim=-1)
    logits = a @ b.T
    if temperature is not None:
        if not isinstance(temperature, Tensor) and temperature <= 0:
            raise ValueError(f"temperature must be > 0; got {temperature}")
        logits = logits / temperature
    if mask_duplicate_texts:
        if texts is None:
            raise ValueError("mask_duplicate_texts needs the batch's texts (strings or ids)")
        ids = _text_ids(texts, batch, logits.device)
        duplicate = (ids[:, None] == ids[None, :]) & ~torch.eye(batch, dtype=torch.bool, device=logits.device)
        logits = logits.masked_fill(duplicate, float("-inf"))
    labels = torch.arange(batch, device=logits.device)
    return (F.cross_entropy(logits, labels) + F.cross_entropy(logits.T, labels)) / 2


@_full_precision
def progress_loss(*, e_start: Tensor, e_end: Tensor, text_emb: Tensor, texts: Sequence[str] | Tensor,
                  temperature: float = 0.1) -> Tensor:
    """The progress term (open-liv's, not the paper's): InfoNCE over texts of the value's rise.

    For sample i and each sample j's text, rise_ij = cos(e_end_i, text_j) − cos(e_start_i, text_j);
    cross-entropy of rise_i / temperature with j = i the positive and the samples of another caption
    the negatives (those sharing i's caption are left out). Drawer-open and drawer-close share their
    states in opposite order, so only this asks the words for the direction. With one caption in the
    batch there is nothing to contrast and the term is 0.
    """
    batch = _check_batch({"e_start": e_start, "e_end": e_end, "text_emb": text_emb})
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0; got {temperature}")
    b = F.normalize(text_emb.float(), dim=-1)
    rise = F.normalize(e_end.float(), dim=-1) @ b.T - F.normalize(e_start.float(), dim=-1) @ b.T
    ids = _text_ids(texts, batch, rise.device)
    same = (ids[:, None] == ids[None, :]) & ~torch.eye(batch, dtype=torch.bool, device=rise.device)
    logits = (rise / temperature).masked_fill(same, float("-inf"))
    return F.cross_entropy(logits, torch.arange(batch, device=rise.device))


@dataclass
class LossTerms:
    """A total loss and its named parts (None where a term was not computed)."""

    total: Tensor
    infonce: Tensor | None = None
    vip_image: Tensor | None = None
    vip_text: Tensor | None = None
    tcn: Tensor | None = None
    progress: Tensor | None = None

    def metrics(self) -> dict[str, float]:
        """Plain floats named as the training logs name them (`loss/total`, `loss/vip_image`, ...)."""
        return {f"loss/{name}": float(v.detach()) for name, v in vars(self).items() if v is not None}


@_full_precision
def liv_loss(
    *,
    e0: Tensor,
    eg: Tensor,
    et: Tensor,
    et1: Tensor,
    etext: Tensor,
    text_emb: Tensor | None,
    clip_weight: float = 1.0,
    vision_weight: float = 1.0,
    lang_weight: float = 0.0,
    gamma: float = 0.98,
    num_negatives: int = 0,
    temperature: float | Tensor | None = None,
    texts: Sequence[str] | Tensor | None = None,
    mask_duplicate_texts: bool = False,
    generator: torch.Generator | None = None,
    tcn_weight: float = 0.0,
    tcn0: Tensor | None = None,
    tcn1: Tensor | None = None,
    tcn2: Tensor | None = None,
    progress_weight: float = 0.0,
    progress_temperature: float = 0.1,
) -> LossTerms:
    """LIV = clip_weight·InfoNCE(etext, text) + vision_weight·VIP(goal eg) + lang_weight·VIP(goal text)
    [+ tcn_weight·TCN(tcn0 < tcn1 < tcn2), 3 negatives, computed after the VIP terms' negatives]
    [+ progress_weight·progress(e0 → etext, over `texts`)].

    Keywords name the embeddings of the sampler's frame stack (o0, og, ot, ot1, otext) and of the
    sample's text. Fine-tuning uses weights
    (1, 1, 0); pre-training (1, 1, 1) with 3 negatives. Terms with weight 0 are not computed. For m
    transitions per sample, et and et1 hold B·m rows (transition k of every sample, then k+1) and e0,
    eg B rows: they are repeated to match.
    """
    if et.shape[0] != e0.shape[0]:
        pairs, rem = divmod(et.shape[0], e0.shape[0])
        if rem:
            raise ValueError(f"et has {et.shape[0]} rows, not a multiple of the batch ({e0.shape[0]})")
        vip_e0, vip_eg = e0.repeat(pairs, 1), eg.repeat(pairs, 1)
        vip_text = None if text_emb is None else text_emb.repeat(pairs, 1)
    else:
        vip_e0, vip_eg, vip_text = e0, eg, text_emb
    total = torch.zeros((), device=e0.device)
    terms = LossTerms(total=total)
    if clip_weight:
        terms.infonce = infonce_loss(etext, text_emb, temperature=temperature, texts=texts,
                                     mask_duplicate_texts=mask_duplicate_texts)
        total = total + clip_weight * terms.infonce
    if vision_weight:
        terms.vip_image = vip_loss(e0=vip_e0, eg=vip_eg, et=et, et1=et1, gamma=gamma,
                                   num_negatives=num_negatives, generator=generator)
        total = total + vision_weight * terms.vip_image
    if lang_weight:
        terms.vip_text = vip_loss(e0=vip_e0, eg=vip_text, et=et, et1=et1, gamma=gamma,
                                  num_negatives=num_negatives, generator=generator)
        total = total + lang_weight * terms.vip_text
    if tcn_weight:
        if tcn0 is None or tcn1 is None or tcn2 is None:
            raise ValueError("tcn_weight needs the TCN triplet's embeddings tcn0, tcn1, tcn2")
        terms.tcn = tcn_loss(tcn0=tcn0, tcn1=tcn1, tcn2=tcn2, num_negatives=3, generator=generator)
        total = total + tcn_weight * terms.tcn
    if progress_weight:
        if text_emb is None or texts is None:
            raise ValueError("progress_weight needs the samples' text embeddings and their texts (strings or ids)")
        terms.progress = progress_loss(e_start=e0, e_end=etext, text_emb=text_emb, texts=texts,
                                       temperature=progress_temperature)
        total = total + progress_weight * terms.progress
    terms.total = total
    return terms


@_full_precision
def tcn_loss(*, tcn0: Tensor, tcn1: Tensor, tcn2: Tensor, num_negatives: int = 3,
             generator: torch.Generator | None = None) -> Tensor:
    """R3M's time-contrastive loss on frames t0 < t1 < t2 of each clip (the sampler's tcn0, tcn1,
    tcn2); similarity −‖a − b‖₂.

    Anchored at t2: positive (t2,t1) against (t2,t0) and (t2, another video's t2); anchored at t0:
    positive (t0,t1) against (t0,t2) and (t0, another video's t0); `num_negatives` random
    permutations of the batch give the other videos (as R3M draws them); the two terms are averaged.
    """
    batch = _check_batch({"tcn0": tcn0, "tcn1": tcn1, "tcn2": tcn2})
    e0, e1, e2 = tcn0.float(), tcn1.float(), tcn2.float()

    def sim(a: Tensor, b: Tensor) -> Tensor:
        return -torch.linalg.vector_norm(a - b, dim=-1)

    sim_02, sim_12, sim_01 = sim(e2, e0), sim(e2, e1), sim(e1, e0)
    neg0, neg2 = [], []
    for _ in range(num_negatives):
        perm0, perm2 = _permutations(batch, 2, generator, e0.device)
        neg0.append(sim(e0, e0[perm0]))
        neg2.append(sim(e2, e2[perm2]))
    anchored_t2 = torch.logsumexp(torch.stack([sim_12, sim_02, *neg2], dim=-1), dim=-1) - sim_12
    anchored_t0 = torch.logsumexp(torch.stack([sim_01, sim_02, *neg0], dim=-1), dim=-1) - sim_01
    return ((anchored_t2 + anchored_t0) / 2).mean()


@_full_precision
def tcn_clip_loss(
    *,
    tcn0: Tensor,
    tcn1: Tensor,
    tcn2: Tensor,
    etext: Tensor,
    text_emb: Tensor | None,
    tcn_alpha: float = 0.5,
    num_negatives: int = 3,
    temperature: float | Tensor | None = None,
    texts: Sequence[str] | Tensor | None = None,
    mask_duplicate_texts: bool = False,
    generator: torch.Generator | None = None,
) -> LossTerms:
    """The TCN+CLIP baseline: tcn_alpha·TCN(t0 < t1 < t2) + (1 − tcn_alpha)·InfoNCE(etext, text)."""
    if not 0.0 <= tcn_alpha <= 1.0:
        raise ValueError(f"tcn_alpha must lie in [0, 1]; got {tcn_alpha}")
    tcn = tcn_loss(tcn0=tcn0, tcn1=tcn1, tcn2=tcn2, num_negatives=num_negatives, generator=generator)
    nce = infonce_loss(etext, text_emb, temperature=temperature, texts=texts,
                       mask_duplicate_texts=mask_duplicate_texts)
    return LossTerms(total=tcn_alpha * tcn + (1.0 - tcn_alpha) * nce, infonce=nce, tcn=tcn)
