"""Frames to model inputs: dtype rules, resize the shorter side + centre crop, CLIP normalisation.

Shared by the model (inference and training inputs) and the sampler (which brings frames to the
model's size before batching), so the data package needs neither the model nor open_clip.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def frames_to_tensor(frames: Any) -> torch.Tensor:
    """Frames as a float (B,3,H,W) tensor in [0,1].

    Accepts (B,3,H,W) / (3,H,W) tensors, (B,H,W,3) / (H,W,3) uint8 arrays or tensors, and lists of
    (H,W,3) uint8 arrays or PIL images. The range is decided by dtype: uint8 means [0,255], float
    means [0,1]; a float input outside [0,1] is an error.
    """
    if isinstance(frames, (list, tuple)):
        if not frames:
            raise ValueError("no frames given (empty list)")
        frames = np.stack([np.asarray(f) for f in frames])
    if isinstance(frames, np.ndarray):
        if frames.dtype != np.uint8:
            raise TypeError(f"numpy frames must be uint8 (B,H,W,3); got dtype {frames.dtype} "
                            f"(pass float images as a (B,3,H,W) torch tensor in [0,1])")
        frames = np.ascontiguousarray(frames)
        t = torch.from_numpy(frames if frames.flags.writeable else frames.copy())
        channels_last_input = True
    elif isinstance(frames, torch.Tensor):
        t = frames
        channels_last_input = None
    else:
        raise TypeError(f"frames must be a torch tensor, a numpy uint8 array or a list of images; "
                        f"got {type(frames).__name__}")
    if t.ndim == 3:
        t = t.unsqueeze(0)
    if t.ndim != 4:
        raise ValueError(f"frames must have shape (B,3,H,W) or (B,H,W,3); got {tuple(t.shape)}")
    if channels_last_input is None:
        channels_last_input = t.shape[1] != 3 and t.shape[-1] == 3
    if channels_last_input:
        if t.shape[-1] != 3:
            raise ValueError(f"(B,H,W,3) frames need 3 channels last; got shape {tuple(t.shape)}")
        t = t.permute(0, 3, 1, 2)
    elif t.shape[1] != 3:
        raise ValueError(f"frames must have 3 colour channels; got shape {tuple(t.shape)}")
    if t.shape[0] == 0:
        raise ValueError("no frames given (batch of size 0)")
    if t.dtype == torch.uint8:
        return t.float().div_(255.0)
    if not t.is_floating_point():
        raise TypeError(f"frames must be uint8 (0-255) or float (0-1); got dtype {t.dtype}")
    t = t.float()
    lo, hi = (float(v) for v in torch.aminmax(t))
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise ValueError("float frames contain NaN or infinite values")
    if lo < 0.0 or hi > 1.0:
        raise ValueError(f"float frames must lie in [0,1]; got values in [{lo:.4g}, {hi:.4g}] "
                         f"(pass uint8 for 0-255 pixels)")
    return t


def resize_shorter_and_crop(images: torch.Tensor, size: int) -> torch.Tensor:
    """Resize the shorter side to `size` (bilinear, no antialias) and centre-crop to size x size.

    Matches torchvision's Resize(size) + CenterCrop(size) on tensors as the original release ran
    them (torchvision < 0.17, where tensors were resized without antialiasing).
    """
    h, w = images.shape[-2:]
    short, long = (h, w) if h <= w else (w, h)
    if short != size:
        new_long = int(size * long / short)
        out = (size, new_long) if h <= w else (new_long, size)
        images = F.interpolate(images, size=out, mode="bilinear", align_corners=False, antialias=False)
        h, w = out
    top = int(round((h - size) / 2.0))
    left = int(round((w - size) / 2.0))
    return images[..., top:top + size, left:left + size]


def preprocess_frames(frames: Any, size: int, device: torch.device | str | None = None) -> torch.Tensor:
    """LIV preprocessing: to [0,1], shorter side to `size`, centre crop, CLIP normalisation."""
    if isinstance(frames, np.ndarray) and frames.dtype == np.uint8:
        frames = np.ascontiguousarray(frames)
        frames = torch.from_numpy(frames if frames.flags.writeable else frames.copy())  # moved as uint8
        if frames.shape[-1] == 3:
            frames = frames.permute(*range(frames.ndim - 3), -1, -3, -2)
    if isinstance(frames, torch.Tensor) and device is not None:
        frames = frames.to(device)  # resize on the target device, and move uint8 rather than float
    t = frames_to_tensor(frames)
    if device is not None:
        t = t.to(device)
    t = resize_shorter_and_crop(t, size)
    mean = torch.tensor(CLIP_MEAN, device=t.device).view(1, 3, 1, 1)
    std = torch.tensor(CLIP_STD, device=t.device).view(1, 3, 1, 1)
    return (t - mean) / std
