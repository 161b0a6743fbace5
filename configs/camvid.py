"""CamVid (11 classes, 480×360 frames) at a chosen training resolution.

    python -m sfs_jax.train --config configs/camvid.py --config.data.root=../shared/data/CamVid
    python -m sfs_jax.train --config configs/camvid.py --config.data.train_resize='(240,320)' \
        --config.data.crop='(240,320)' --config.data.eval_size='(240,320)'   # half resolution
"""

from pathlib import Path

from sfs_jax.config import base_config

DEFAULT_ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "CamVid"


def get_config():
    c = base_config()
    c.model.name = "bisenet"
    c.model.dcrm.enabled = True
    c.model.dcrm.pool = 20
    c.data.source = "camvid"
    c.data.root = str(DEFAULT_ROOT)
    c.data.classes = "camvid"
    c.data.scale_range = (0.5, 2.0)
    c.data.crop = (360, 480)
    c.data.flip = 0.5
    c.data.batch_size = 8
    c.data.num_workers = 2
    c.train.steps = 20_000
    c.train.warmup = 500
    c.train.lr = 0.01
    c.train.log_every = 50
    c.train.eval_every = 1_000
    c.train.checkpoint_every = 1_000
    c.eval.split = "val"
    return c
