"""Reading foreign weights: released LIV `model.pt`, LIV snapshots, OpenAI CLIP files, open_clip files.

Every format ends as one state dict with OpenAI CLIP key names and fp32 tensors, loaded strictly.
Errors name the file and the problem: missing/unexpected keys, the architecture the file looks
like, a truncated file, a file that is not a checkpoint, a TorchScript file loaded without opt-in.
"""

from __future__ import annotations

import hashlib
import logging
import os
import pickle
import struct
import urllib.error
import urllib.request
import zipfile
from pathlib import Path
from typing import Any, Callable, Mapping

import torch
from torch import nn

from .jobs import atomic_path

# OpenAI's CLIP files carry three ints beside the weights (open_clip drops them too); TorchScript
# archives also hold the text tower's causal mask, which open_clip rebuilds as a non-persistent buffer.
_OPENAI_EXTRA_KEYS = ("input_resolution", "context_length", "vocab_size", "attn_mask")
# Wrappers seen in the wild: LIV's DataParallel (`module.model.`), LIV snapshots (`model.`),
# open_clip DDP training checkpoints (`module.`), and our own LIVModel (`clip.`).
_PREFIXES = ("module.", "model.", "clip.")
_MAX_LISTED = 8
log = logging.getLogger(__name__)


class CheckpointError(ValueError):
    """A weights file that cannot be read or does not fit the requested architecture."""


# ----------------------------------------------------------------------------------------------------
# Reading files


def _is_torchscript(names: list[str]) -> bool:
    return any(n.endswith("/constants.pkl") or "/code/" in n for n in names)


def read_state_dict(path: str | os.PathLike, *, allow_torchscript: bool = False) -> dict[str, torch.Tensor]:
    """Read any supported weights file into a state dict (OpenAI CLIP key names, fp32 tensors)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"weights file not found: {path}")
    if path.is_dir():
        raise CheckpointError(f"{path} is a directory; load model directories with create_model({str(path)!r})")
    size = path.stat().st_size
    if size == 0:
        raise CheckpointError(f"{path}: empty file (0 bytes), not a checkpoint")
    with open(path, "rb") as f:
        head = f.read(16)

    if head[:4] == b"PK\x03\x04":
        obj = _read_zip_checkpoint(path, allow_torchscript)
    elif _looks_like_safetensors(head, size):
        obj = _read_safetensors(path)
    elif head[:1] == b"\x80":  # a pickle: torch.save's legacy (pre-1.6) format
        obj = _torch_load(path)
    else:
        raise CheckpointError(f"{path}: not a checkpoint (neither a torch.save/TorchScript zip archive nor "
                              f"a safetensors file; it starts with {head[:8]!r})")
    return normalize_state_dict(obj, source=str(path))


def read_model_directory_weights(path: Path) -> dict[str, torch.Tensor]:
    """A model directory's model.safetensors: safetensors only (a pickle there is refused unread)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (a model directory holds config.json and model.safetensors)")
    with open(path, "rb") as f:
        head = f.read(16)
    if not _looks_like_safetensors(head, path.stat().st_size):
        kind = ("a pickle or torch.save archive" if head[:1] == b"\x80" or head[:4] == b"PK\x03\x04"
                else "not safetensors")
        raise CheckpointError(f"{path}: {kind}, not a safetensors file; a model directory's weights are "
                              f"safetensors only (write them with save_pretrained or `liv convert`)")
    return normalize_state_dict(_read_safetensors(path), source=str(path))


def _looks_like_safetensors(head: bytes, size: int) -> bool:
    if len(head) < 9:
        return False
    (header_len,) = struct.unpack("<Q", head[:8])
    return head[8:9] == b"{" and 0 < header_len < 100_000_000


def _read_safetensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except SafetensorError as e:
        raise CheckpointError(f"{path}: truncated or corrupt safetensors file ({e})") from e


def _read_zip_checkpoint(path: Path, allow_torchscript: bool) -> Any:
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
    except zipfile.BadZipFile as e:
        raise CheckpointError(f"{path}: truncated or corrupt file (a torch.save zip archive whose end is "
                              f"missing: {e}); download or copy it again") from e
    if _is_torchscript(names):
        if not allow_torchscript:
            raise CheckpointError(
                f"{path} is a TorchScript archive (as OpenAI's CLIP downloads are); loading it runs code "
                f"stored in the file. If you trust it, pass allow_torchscript=True "
                f"(CLI: --allow-torchscript), or convert it once to safetensors.")
        try:
            return torch.jit.load(str(path), map_location="cpu").state_dict()
        except RuntimeError as e:
            raise CheckpointError(f"{path}: TorchScript archive could not be loaded ({e})") from e
    return _torch_load(path)


def _torch_load(path: Path) -> Any:
    try:
        return torch.load(str(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise CheckpointError(f"{path}: holds Python objects other than tensors and plain containers, so "
                              f"it is not loaded (weights_only=True): {str(e).splitlines()[0]}") from e
    except (RuntimeError, EOFError) as e:
        raise CheckpointError(f"{path}: truncated or corrupt checkpoint ({str(e).splitlines()[0]})") from e


def normalize_state_dict(obj: Any, source: str = "checkpoint") -> dict[str, torch.Tensor]:
    """Unwrap a loaded checkpoint into OpenAI CLIP key names with fp32 tensors.

    Handles our own `liv train` checkpoints (their `model` entry), `{"liv": ...}` (released LIV and
    its training snapshots), `{"state_dict": ...}`
    (open_clip training checkpoints), the prefixes `module.`, `model.`, `clip.`, and OpenAI's three
    extra int entries (and a TorchScript archive's attention mask).
    """
    if isinstance(obj, Mapping) and obj.get("format") == "open_liv-train" and isinstance(obj.get("model"), Mapping):
        log.info("%s: a liv train checkpoint; loading its model weights of step %s (not its optimiser)", source,
                 obj.get("step"))
        obj = obj["model"]
    if isinstance(obj, Mapping):
        for wrapper in ("liv", "state_dict"):
            if wrapper in obj and isinstance(obj[wrapper], Mapping):
                obj = obj[wrapper]
                break
    if not isinstance(obj, Mapping) or not obj:
        raise CheckpointError(f"{source}: no state dict found (got {type(obj).__name__})")
    not_tensors = [k for k, v in obj.items() if not isinstance(v, torch.Tensor) and k not in _OPENAI_EXTRA_KEYS]
    if not_tensors:
        raise CheckpointError(f"{source}: no state dict found; top-level entries that are not tensors: "
                              f"{_listing(not_tensors)}")
    state = dict(obj)
    changed = True
    while changed:
        changed = False
        for prefix in _PREFIXES:
            if all(k.startswith(prefix) for k in state):
                state = {k[len(prefix):]: v for k, v in state.items()}
                changed = True
    for key in _OPENAI_EXTRA_KEYS:
        state.pop(key, None)
    return {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()}


# ----------------------------------------------------------------------------------------------------
# Strict loading with diagnostics


def _listing(keys: list[str]) -> str:
    keys = sorted(keys)
    shown = ", ".join(keys[:_MAX_LISTED])
    return shown + (f", ... ({len(keys)} in all)" if len(keys) > _MAX_LISTED else "")


def describe_state_dict(state: Mapping[str, torch.Tensor]) -> str:
    """A short description of the CLIP architecture a state dict holds, from its shapes."""
    parts = []
    if "visual.attnpool.c_proj.weight" in state and "visual.layer1.0.conv1.weight" in state:
        layers = [len({k.split(".")[2] for k in state if k.startswith(f"visual.layer{b}.")}) for b in (1, 2, 3, 4)]
        parts.append(f"ModifiedResNet image tower (layers {layers}, width "
                     f"{state['visual.layer1.0.conv1.weight'].shape[0]})")
    elif "visual.proj" in state and "visual.conv1.weight" in state:
        conv = state["visual.conv1.weight"].shape
        parts.append(f"ViT image tower (width {conv[0]}, patch {conv[-1]})")
    elif any(k.startswith("visual.") for k in state):
        parts.append("an unfamiliar image tower")
    else:
        parts.append("no CLIP image tower")
    if "text_projection" in state:
        parts.append(f"{state['text_projection'].shape[1]}-d embeddings")
    if "ln_final.weight" in state:
        parts.append(f"text width {state['ln_final.weight'].shape[0]}")
    return ", ".join(parts)


def load_strict(module: nn.Module, state: Mapping[str, torch.Tensor], *, target: str, source: str,
                guess_architecture: Callable[[Mapping[str, torch.Tensor]], str | None] | None = None) -> None:
    """Load `state` into `module` strictly; on mismatch, raise an error that says what and why
    (naming the architecture the file fits, when `guess_architecture` finds one)."""
    own = module.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    mismatched = [f"{k} (file {tuple(state[k].shape)}, model {tuple(own[k].shape)})"
                  for k in own if k in state and state[k].shape != own[k].shape]
    if missing or unexpected or mismatched:
        lines = [f"{source} does not fit architecture {target!r}:"]
        if missing:
            lines.append(f"  missing keys ({len(missing)}): {_listing(missing)}")
        if unexpected:
            lines.append(f"  unexpected keys ({len(unexpected)}): {_listing(unexpected)}")
        if mismatched:
            lines.append(f"  shape mismatches ({len(mismatched)}): {_listing(mismatched)}")
        guess = guess_architecture(state) if guess_architecture is not None else None
        if not (missing or unexpected) and all(k.endswith("positional_embedding") and k.startswith("visual.")
                                               for k in own if k in state and state[k].shape != own[k].shape):
            lines.append("  only the image tower's position embeddings differ: the weights are of another input "
                         "size (a run trained with --image-size N); load the run's final/ model folder, which "
                         "records its size, as --model RUN/final")
        elif guess is not None:
            lines.append(f"  the file looks like architecture {guess!r}: pass --arch {guess} "
                         f"(Python: create_model({guess!r}, pretrained=...))")
        else:
            lines.append(f"  the file holds {describe_state_dict(state)}")
        raise CheckpointError("\n".join(lines))
    module.load_state_dict(state, strict=True)


# ----------------------------------------------------------------------------------------------------
# Tags and downloads

# Released LIV weights (RN50) are published by the authors on the Hugging Face Hub.
LIV_URL = "https://huggingface.co/jasonyma/LIV/resolve/main/model.pt"


def cache_dir() -> Path:
    """Where downloaded weights live: $OPEN_LIV_CACHE, else ~/.cache/open_liv."""
    return Path(os.environ.get("OPEN_LIV_CACHE", Path.home() / ".cache" / "open_liv"))


def _openai_url(arch: str) -> str:
    import open_clip

    name = {"RN50": "RN50-quickgelu", "ViT-B-32": "ViT-B-32-quickgelu"}.get(arch, arch)
    cfg = open_clip.get_pretrained_cfg(name, "openai")
    if not cfg or not cfg.get("url"):
        raise CheckpointError(f"no OpenAI CLIP weights are published for architecture {arch!r}")
    return cfg["url"]


def resolve_pretrained(arch: str, pretrained: str | os.PathLike) -> Path:
    """A local path for `pretrained`: a file path as it is, or a tag (`liv`, `openai`) from the cache.

    A tag's file is downloaded once into `cache_dir()`; OpenAI files are checked against the SHA-256
    in their URL.
    """
    if str(pretrained) not in ("liv", "openai"):
        return Path(pretrained)
    if pretrained == "liv":
        if arch != "RN50":
            raise CheckpointError(f"released LIV weights exist for 'RN50' only, not {arch!r}")
        url, sha256, dest = LIV_URL, None, cache_dir() / "liv" / "resnet50" / "model.pt"
    else:
        url = _openai_url(arch)
        sha256, dest = url.rsplit("/", 2)[-2], cache_dir() / "openai" / url.rsplit("/", 1)[-1]
    if not dest.exists():
        download(url, dest, sha256=sha256)
    return dest


def download(url: str, dest: str | os.PathLike, *, sha256: str | None = None, timeout: float = 30.0) -> Path:
    """Download `url` to `dest` via a temporary file renamed on success (never a partial file)."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha256()
    try:
        with atomic_path(dest) as tmp_name:
            with open(tmp_name, "wb") as out, urllib.request.urlopen(url, timeout=timeout) as response:
                total = int(response.headers.get("Content-Length") or 0) or None
                from tqdm.auto import tqdm

                with tqdm(total=total, unit="B", unit_scale=True, desc=f"downloading {dest.name}",
                          disable=total is None or total < 1 << 20) as bar:
                    while chunk := response.read(1 << 20):
                        out.write(chunk)
                        digest.update(chunk)
                        bar.update(len(chunk))
            if sha256 is not None and digest.hexdigest() != sha256.lower():
                raise CheckpointError(f"{url}: checksum mismatch (expected sha256 {sha256}, got "
                                      f"{digest.hexdigest()}); the download is corrupt")
    except (urllib.error.URLError, OSError, TimeoutError) as e:
        raise CheckpointError(
            f"could not download {url} ({getattr(e, 'reason', e)}). If this machine is offline, download "
            f"the file elsewhere and place it at {dest}, or pass its path (CLI: --init PATH for liv train, "
            f"--pretrained PATH elsewhere; Python: pretrained=PATH)") from e
    return dest

