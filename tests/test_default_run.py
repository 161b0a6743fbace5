"""The built-in default run is the candidate of experiments/default_run.py that was chosen on val,
and that sweep's runs do not depend on the default (its base is the default's config file)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from sfs_jax import config as config_lib
from sfs_jax.studies import spec

SWEEP = Path(__file__).resolve().parents[1] / "experiments" / "default_run.py"


def _sweep_module():
    module_spec = importlib.util.spec_from_file_location("default_run_sweep", SWEEP)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return module


def test_the_default_run_is_the_chosen_candidate():
    module = _sweep_module()  # for CHOSEN; the sweep is read as the sweep command reads it
    sweep = spec.load_sweep(SWEEP)
    runs = spec.expand(sweep)
    configs = spec.build_configs(sweep, runs)
    chosen = [r for r in runs if r.label == module.CHOSEN]
    assert len(chosen) == 1
    assert configs[chosen[0].name].to_dict() == config_lib.get_config().to_dict()
    # every key the default changes is set by every candidate: the sweep is the same experiment
    # whether its base holds the default's values or the schema's
    schema_based = spec.build_configs(sweep, runs, base=config_lib.base_config())
    assert {n: c.to_dict() for n, c in schema_based.items()} == \
        {n: c.to_dict() for n, c in configs.items()}
    assert config_lib.get_config().data.source != config_lib.base_config().data.source


def test_the_tiny_test_config_is_the_same_from_the_command_line_and_from_the_schema():
    import _tiny_net

    from sfs_jax import cli

    config, _ = cli.load_config(_tiny_net.tiny_args())
    assert config.to_dict() == _tiny_net.tiny_config().to_dict()
