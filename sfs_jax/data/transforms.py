"""Augmentations as pure functions of (example, numpy Generator), built on OpenCV.

Images stay uint8 RGB, labels uint8 with ``IGNORE`` in padding; labels are always resampled with
nearest neighbour (pixel-centre aligned, ``INTER_NEAREST_EXACT``) so they stay aligned with the
bilinearly resampled image. The grain wrapper lives in ``loader.py`` so this module has no grain
dependency.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from sfs_jax.classes import IGNORE

Example = dict[str, Any]


def resize(example: Example, size: Sequence[int]) -> Example:
    """Resize to ``size`` = (h, w): image bilinear, label nearest."""
    h, w = int(size[0]), int(size[1])
    image, label = example["image"], example["label"]
    if image.shape[:2] == (h, w):
        return dict(example)
    out = dict(example)
    out["image"] = cv2.resize(image, (w, h), interpolation=cv2.INTER_LINEAR)
    out["label"] = cv2.resize(label, (w, h), interpolation=cv2.INTER_NEAREST_EXACT)
    return out


def random_scale(example: Example, rng: np.random.Generator,
                 scale_range: Sequence[float]) -> Example:
    """Scale both sides by one factor drawn uniformly from ``scale_range`` = (a, b)."""
    a, b = float(scale_range[0]), float(scale_range[1])
    s = a if a == b else rng.uniform(a, b)
    h, w = example["label"].shape
    return resize(example, (max(1, round(h * s)), max(1, round(w * s))))


def pad_to(example: Example, size: Sequence[int]) -> Example:
    """Pad bottom/right up to at least ``size``: image with 0, label with ``IGNORE``."""
    h, w = example["label"].shape
    ph, pw = max(int(size[0]) - h, 0), max(int(size[1]) - w, 0)
    if not ph and not pw:
        return dict(example)
    out = dict(example)
    out["image"] = cv2.copyMakeBorder(example["image"], 0, ph, 0, pw, cv2.BORDER_CONSTANT,
                                      value=(0, 0, 0))
    out["label"] = cv2.copyMakeBorder(example["label"], 0, ph, 0, pw, cv2.BORDER_CONSTANT,
                                      value=IGNORE)
    return out


def random_crop(example: Example, rng: np.random.Generator, size: Sequence[int]) -> Example:
    """A uniformly placed ``size`` window (pads first where the example is smaller)."""
    example = pad_to(example, size)
    ch, cw = int(size[0]), int(size[1])
    h, w = example["label"].shape
    y = int(rng.integers(0, h - ch + 1))
    x = int(rng.integers(0, w - cw + 1))
    out = dict(example)
    out["image"] = np.ascontiguousarray(example["image"][y:y + ch, x:x + cw])
    out["label"] = np.ascontiguousarray(example["label"][y:y + ch, x:x + cw])
    return out


def random_flip(example: Example, rng: np.random.Generator, p: float = 0.5) -> Example:
    """Mirror left-right with probability ``p``."""
    if p <= 0 or rng.random() >= p:
        return dict(example)
    out = dict(example)
    out["image"] = np.ascontiguousarray(example["image"][:, ::-1])
    out["label"] = np.ascontiguousarray(example["label"][:, ::-1])
    return out


def color_jitter(example: Example, rng: np.random.Generator, strength: float) -> Example:
    """Brightness, contrast and saturation factors drawn from [1 - s, 1 + s]; labels untouched."""
    if strength <= 0:
        return dict(example)
    lo, hi = max(0.0, 1 - strength), 1 + strength
    brightness, contrast, saturation = rng.uniform(lo, hi, 3)
    img = example["image"].astype(np.float32) * brightness
    grey = img @ np.array([0.299, 0.587, 0.114], np.float32)
    img = (img - grey.mean()) * contrast + grey.mean()
    grey = (img @ np.array([0.299, 0.587, 0.114], np.float32))[..., None]
    img = (img - grey) * saturation + grey
    out = dict(example)
    out["image"] = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    return out


@dataclass(frozen=True)
class AugmentConfig:
    """The training augmentation, as plain data (see ``from_data_config``)."""

    crop: tuple[int, int]
    scale_range: tuple[float, float] = (0.5, 2.0)
    flip: float = 0.5
    color_jitter: float = 0.0
    resize: tuple[int, int] | None = None  # applied before the random scale

    @classmethod
    def from_data_config(cls, data_config: Any) -> AugmentConfig:
        crop = tuple(int(v) for v in data_config.crop)
        if len(crop) != 2 or min(crop) <= 0:
            raise ValueError(f"data.crop must be (h, w) with positive sides, got {crop}")
        scale = tuple(float(v) for v in data_config.scale_range)
        if len(scale) != 2 or not 0 < scale[0] <= scale[1]:
            raise ValueError(f"data.scale_range must be (a, b) with 0 < a <= b, got {scale}")
        resize_to = tuple(int(v) for v in data_config.train_resize or ())
        if resize_to and len(resize_to) != 2:
            raise ValueError(f"data.train_resize must be () or (h, w), got {resize_to}")
        return cls(crop, scale, float(data_config.flip), float(data_config.color_jitter),
                   resize_to or None)


def augment(example: Example, rng: np.random.Generator, cfg: AugmentConfig) -> Example:
    """[resize] -> random scale -> pad -> random crop -> flip -> [colour jitter]."""
    if cfg.resize:
        example = resize(example, cfg.resize)
    example = random_scale(example, rng, cfg.scale_range)
    example = random_crop(example, rng, cfg.crop)
    example = random_flip(example, rng, cfg.flip)
    return color_jitter(example, rng, cfg.color_jitter)


def eval_transform(example: Example, size: Sequence[int] | None = None) -> Example:
    """Evaluation: the whole image, optionally resized to a fixed ``size`` = (h, w)."""
    return resize(example, size) if size else dict(example)
