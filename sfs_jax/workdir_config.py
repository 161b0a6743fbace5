"""A config file for ``--config sfs_jax/workdir_config.py:PATH``: the stored config of a training
run, so commands that take a run's config go through the one config path.

``PATH`` is a ``config.json`` (any JSON config saved by ``config.to_json``) or a run folder: its
``config.json``, or for a folder of seeds trained together (``seed=K/config.json``) the group's
config (the lowest seed, ``train.num_seeds`` = the number of seed folders).
"""

from __future__ import annotations

from pathlib import Path

import ml_collections

from sfs_jax import config as config_lib
from sfs_jax import files

FILE = str(Path(__file__).resolve())


def group_seeds(workdir: str | Path) -> list[int]:
    """The seeds of the ``seed=K`` run folders under ``workdir`` that hold a ``config.json``."""
    names = [p.parent.name.split("=", 1)[1] for p in Path(workdir).glob("seed=*/config.json")]
    return sorted(int(n) for n in names if n.isdigit())


def stored_config_path(workdir: str | Path) -> Path | None:
    """The ``config.json`` describing the run in ``workdir`` (or its seed group), if any."""
    workdir = Path(workdir)
    if (workdir / "config.json").is_file():
        return workdir / "config.json"
    seeds = group_seeds(workdir)
    return workdir / f"seed={seeds[0]}" / "config.json" if seeds else None


def get_config(path: str) -> ml_collections.ConfigDict:
    """The config stored at ``path`` (a JSON file or a run folder); errors name the file."""
    target = Path(path)
    seeds: list[int] = []
    if target.is_dir():
        found = stored_config_path(target)
        if found is None:
            raise FileNotFoundError(f"{target / 'config.json'} not found: "
                                    f"is {target} a training workdir?")
        seeds = group_seeds(target) if found.parent != target else []
        target = found
    data = files.read_json(target)
    if data is None:
        raise FileNotFoundError(f"config file not found: {target}")
    if not isinstance(data, dict):
        raise ValueError(f"{target}: a JSON config must be an object of config keys")
    try:
        config = config_lib.from_dict(data)
    except KeyError as e:
        raise KeyError(f"{target}: {e.args[0]}") from None
    if seeds:
        config = config_lib.apply_overrides(config, {"train.num_seeds": len(seeds),
                                                     "seed": seeds[0]})
    return config
