"""The built-in default: BiSeNet (ResNet-18) + DCRM on synthetic SFS scenes, a few minutes on a CPU.

    python -m sfs_jax.train                       # same as --config configs/default.py
"""

from sfs_jax.config import base_config


def get_config():
    return base_config()
