"""A tiny trained workdir shared by the deployment tests, built once per test process.

Not a conftest: the test modules import these helpers and wrap them in fixtures. ``functools.cache``
makes "once per process" hold whichever module asks first (a session-scoped fixture imported into
several modules would be a separate fixture per module).
"""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from pathlib import Path

import numpy as np

from sfs_jax import config as config_lib
from sfs_jax.data.synthetic import SyntheticSource
from sfs_jax.deploy.predictor import Predictor
from sfs_jax.training import train

SIZE = (32, 48)  # (h, w) of the synthetic scenes the tiny model is trained on

TINY = {
    "model.name": "bisenet", "model.dcrm.enabled": True, "model.dcrm.hidden": (8,),
    "data.synthetic_size": SIZE, "data.crop": SIZE, "data.synthetic_count": 4,
    "data.batch_size": 2, "data.scale_range": (1.0, 1.0), "data.flip": 0.0,
    "train.steps": 2, "train.warmup": 1, "train.log_every": 1, "train.eval_every": 2,
    "train.checkpoint_every": 2, "train.progress": False,
    "eval.num_images": 1, "eval.num_vis": 1,
}


def tiny_config():
    return config_lib.apply_overrides(config_lib.base_config(), TINY)


@functools.cache
def tiny_workdir() -> Path:
    """``train.run`` of BiSeNet + DCRM for 2 steps on 32×48 synthetic scenes."""
    root = Path(tempfile.mkdtemp(prefix="sfs_deploy_tests_"))
    atexit.register(shutil.rmtree, root, True)
    workdir = root / "run"
    train.run(tiny_config(), workdir)
    return workdir


@functools.cache
def tiny_predictor() -> Predictor:
    return Predictor.from_workdir(tiny_workdir())


def scenes(n: int, size: tuple[int, int] = SIZE, split: str = "val") -> tuple[np.ndarray,
                                                                              np.ndarray]:
    """``n`` synthetic scenes: uint8 images [n, h, w, 3] (RGB) and labels [n, h, w]."""
    source = SyntheticSource(n, size, seed=0, split=split)
    items = [source[i] for i in range(n)]
    return (np.stack([it["image"] for it in items]), np.stack([it["label"] for it in items]))
