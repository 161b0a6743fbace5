"""A config file for ``--config sfs_jax/workdir_config.py:WORKDIR/config.json``: the stored config
of a training run, so commands that take a run's config go through the one config path."""

from __future__ import annotations

import ml_collections

from sfs_jax import config as config_lib


def get_config(path: str) -> ml_collections.ConfigDict:
    with open(path) as f:
        return config_lib.from_json(f.read())
