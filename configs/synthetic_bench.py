"""The DCRM study's synthetic benchmark: unbounded training scenes at 128×192.

At 128×192 curbs and braille blocks are several pixels thick (``python -m
sfs_jax.benchmarks.synthetic_stats``; docs/RESULTS.md has the table), training scenes never repeat
(``synthetic_stream``: scene = f(seed, step, row)), and val/test are fixed sets of 256 scenes.

    python -m sfs_jax.train --config configs/synthetic_bench.py --workdir workdirs/bench_vanilla \\
        --config.model.dcrm.enabled=False
"""

from sfs_jax.config import base_config

SIZE = (128, 192)


def get_config():
    c = base_config()
    c.data.source = "synthetic_stream"
    c.data.synthetic_size = SIZE
    c.data.crop = SIZE
    c.data.synthetic_count = 256  # val and test scenes each
    c.data.scale_range = (0.75, 1.5)
    c.data.batch_size = 8
    c.train.steps = 3000
    c.train.warmup = 100
    c.train.log_every = 50
    c.train.eval_every = 250
    c.train.checkpoint_every = 250
    c.train.keep = 1
    return c
