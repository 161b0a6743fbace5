"""A network that compiles in a blink, registered as ``tiny_rel``, and the tiny training config
the reliability tests use (16×16 synthetic scenes, a few steps).

Run as a script it is a command for subprocess tests: ``python tests/_tiny_net.py
train|evaluate|predict|export ARGS`` registers the network, then runs that command's ``main``.
With ``SFS_TEST_GO_FILE`` set, a training waits (holding its workdir) until that file exists
before its first step.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import flax.linen as nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _model_helpers import StandInNet  # noqa: E402

from sfs_jax import config as config_lib  # noqa: E402
from sfs_jax import models  # noqa: E402


class TinyNet(StandInNet):
    """One strided conv: logits at stride 2, no auxiliary heads."""

    @nn.compact
    def __call__(self, x, train):
        x = nn.Conv(4, (3, 3), strides=2, dtype=self.dtype)(x)
        return nn.Conv(self.num_classes, (1, 1), dtype=self.dtype)(nn.relu(x)), ()


class TinyBNNet(StandInNet):
    """A strided conv, BatchNorm and an auxiliary head: what the trainer must carry for a real
    network (BatchNorm statistics, auxiliary losses) at a fraction of BiSeNet's compile time."""

    @nn.compact
    def __call__(self, x, train):
        x = nn.Conv(8, (3, 3), strides=2, use_bias=False, dtype=self.dtype)(x)
        x = nn.BatchNorm(use_running_average=not train, momentum=0.9, axis_name=self.axis_name,
                         dtype=self.dtype)(x)
        x = nn.relu(x)
        logits = nn.Conv(self.num_classes, (1, 1), dtype=self.dtype)(x)
        return logits, (nn.Conv(self.num_classes, (1, 1), dtype=self.dtype, name="aux")(x),)


if "tiny_rel" not in models.MODELS:
    models.register("tiny_rel")(TinyNet)
if "tiny_bn" not in models.MODELS:
    models.register("tiny_bn")(TinyBNNet)

# Sets every key of sfs_jax.config.DEFAULT_RUN, so the command line's default file with these
# overrides is the same config as tiny_config() (tests/test_default_run.py checks it).
TINY = {
    "model.name": "tiny_rel", "model.dcrm.enabled": False, "data.source": "synthetic",
    "data.synthetic_size": (16, 16), "data.crop": (16, 16), "data.synthetic_count": 8,
    "data.batch_size": 2, "data.scale_range": (1.0, 1.0), "data.flip": 0.0,
    "train.steps": 4, "train.warmup": 1, "train.lr": 0.01, "train.log_every": 1,
    "train.eval_every": 2, "train.checkpoint_every": 2, "train.progress": False, "train.loss": "ce",
    "eval.num_images": 2, "eval.num_vis": 0,
}


def tiny_config(**overrides):
    return config_lib.apply_overrides(config_lib.base_config(), {**TINY, **overrides})


def tiny_args(**overrides) -> list[str]:
    """``--config.KEY=VALUE`` arguments of the tiny config (and ``overrides``)."""
    return [f"--config.{k}={json.dumps(list(v)) if isinstance(v, tuple) else v}"
            for k, v in {**TINY, **overrides}.items()]


def _wait_for_go() -> None:
    from sfs_jax.training import train

    go = Path(os.environ["SFS_TEST_GO_FILE"])
    real = train._train_steps

    def waiting(*args, **kwargs):
        Path(f"{go}.ready.{os.getpid()}").touch()
        while not go.exists():
            time.sleep(0.05)
        return real(*args, **kwargs)

    train._train_steps = waiting


TOOLS = {"train": "sfs_jax.training.train", "evaluate": "sfs_jax.training.evaluate",
         "predict": "sfs_jax.deploy.predict", "export": "sfs_jax.deploy.export"}

if __name__ == "__main__":
    import importlib

    command, argv = sys.argv[1], sys.argv[2:]
    if command == "train" and os.environ.get("SFS_TEST_GO_FILE"):
        _wait_for_go()
    sys.exit(importlib.import_module(TOOLS[command]).main(argv))
