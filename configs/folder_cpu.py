"""Your own folder dataset on a CPU: pass only the dataset folder and its class table.

    python -m sfs_jax.data check --config configs/folder_cpu.py \
        --config.data.root=/data/mine --config.data.classes=/data/mine/classes.yaml
    python -m sfs_jax.train --config configs/folder_cpu.py \
        --config.data.root=/data/mine --config.data.classes=/data/mine/classes.yaml

Layout, class-table schema, mask suffixes (``--config.data.mask_suffix=_l`` for ``N.png`` beside
``N_l.png``), list files and id remapping: docs/DATA.md. BiSeNet + DCRM from scratch, 2,000 steps
of batch 4 on 192×256 crops of images scaled by 0.5–1.0, validation on the ``val`` split (also the
final ``eval.json``). On 2 CPU cores a step at this size takes about 7 s (11 s with the cores
shared), so 2,000 steps take about 4 hours, and the first step also compiles (one to several
minutes; ``train.max_minutes`` stops a run with a checkpoint, the same command continues it);
frames much larger than 1280×640 are best resized (``data.train_resize``, ``data.eval_size``).
"""

from sfs_jax.config import base_config


def get_config():
    c = base_config()
    c.model.name = "bisenet"
    c.model.dcrm.enabled = True
    c.data.source = "folder"
    c.data.root = ""  # set with --config.data.root=/path/to/dataset
    c.data.classes = ""  # set with --config.data.classes=sfs or a .yaml/.json class table
    c.data.scale_range = (0.5, 1.0)
    c.data.crop = (192, 256)
    c.data.flip = 0.5
    c.data.batch_size = 4
    c.data.num_workers = 0
    c.train.steps = 2_000
    c.train.warmup = 50
    c.train.log_every = 25
    c.train.eval_every = 500
    c.train.checkpoint_every = 250
    c.eval.split = "val"
    c.eval.num_vis = 6
    return c
