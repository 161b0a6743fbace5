"""The built-in default: BiSeNet (ResNet-18) + DCRM on unbounded synthetic SFS scenes, about five
minutes on a 2-core CPU (``sfs_jax.config.DEFAULT_RUN``, chosen by experiments/default_run.py).

    python -m sfs_jax.train                       # same as --config configs/default.py
"""

from sfs_jax import config


def get_config():
    return config.get_config()
