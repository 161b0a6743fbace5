"""Checkpoint round trip, "last k + best" retention, interrupted saves and corrupt checkpoints."""

import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest
from _xla import with_xla_flag

from sfs_jax.checkpoint import Checkpointer, CheckpointError
from sfs_jax.config import base_config
from sfs_jax.optim import make_optimizer
from sfs_jax.step import TrainState


def _state(seed=0, updates=1):
    """A TrainState with a real optimiser state (momentum trace, masked head scaling, counts)."""
    rng = np.random.default_rng(seed)
    params = {
        "net": {"backbone": {"conv": {"kernel": jnp.asarray(rng.normal(size=(3, 3, 2, 4)),
                                                          jnp.float32)}},
                "head": {"kernel": jnp.asarray(rng.normal(size=(4, 3)), jnp.float32),
                         "bias": jnp.zeros(3)}},
    }
    cfg = ml_collections.ConfigDict({**base_config().train.to_dict(), "head_lr_mult": 10.0})
    tx = make_optimizer(cfg, params)
    opt_state = tx.init(params)
    for _ in range(updates):
        grads = jax.tree_util.tree_map(jnp.ones_like, params)
        upd, opt_state = tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, upd)
    stats = {"bn": {"mean": jnp.asarray(rng.normal(size=4), jnp.float32), "var": jnp.ones(4)}}
    return TrainState(step=jnp.int32(updates), params=params, batch_stats=stats,
                      opt_state=opt_state)


def _assert_trees_equal(a, b):
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    jax.tree_util.tree_map(np.testing.assert_array_equal, a, b)


def test_roundtrip_restores_state_loader_and_metrics(tmp_path):
    state = _state(updates=3)
    loader = {"epoch": 1, "order_seed": 7, "index": [3, 4]}
    with Checkpointer(tmp_path / "ckpt", keep=2) as ck:
        ck.save(3, state, loader_state=loader,
                metrics={"miou": np.float32(0.5), "loss": float("nan")})
        assert ck.latest_step() == 3
    with Checkpointer(tmp_path / "ckpt", keep=2) as ck:  # a fresh process resuming
        target = _state(seed=1, updates=0)
        restored, loader_back, metrics = ck.restore("last", target)
        _assert_trees_equal(restored, state)
        assert int(restored.step) == 3 and restored.step.dtype == jnp.int32
        assert loader_back == loader
        assert metrics["miou"] == pytest.approx(0.5) and metrics["loss"] is None  # NaN → null
        # An abstract target (e.g. jax.eval_shape of the init) works just as well.
        abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), target)
        _assert_trees_equal(ck.restore(3, abstract)[0], state)


def test_keeps_last_k_plus_best(tmp_path):
    mious = [0.1, 0.9, None, 0.3, 0.2, None, 0.4]
    state = _state()
    with Checkpointer(tmp_path, keep=2) as ck:
        for step, miou in enumerate(mious, start=1):
            metrics = None if miou is None else {"miou": miou}
            ck.save(step, state.replace(step=jnp.int32(step)), loader_state={"s": step},
                    metrics=metrics)
        assert ck.all_steps() == [2, 6, 7]  # last two + the best (0.9 at step 2)
        assert ck.best_step() == 2
        best, loader, metrics = ck.restore("best", state)
        assert int(best.step) == 2 and loader == {"s": 2} and metrics == {"miou": 0.9}
    with Checkpointer(tmp_path, keep=2) as ck:  # retention state survives a restart
        assert ck.all_steps() == [2, 6, 7] and ck.best_step() == 2
        ck.save(8, state, metrics={"miou": 0.95})
        assert ck.all_steps() == [7, 8] and ck.best_step() == 8


def test_best_mode_min(tmp_path):
    with Checkpointer(tmp_path, keep=1, best_metric="loss", best_mode="min") as ck:
        for step, loss in enumerate([0.5, 0.2, 0.7], start=1):
            ck.save(step, _state(), metrics={"loss": loss})
        assert ck.all_steps() == [2, 3] and ck.best_step() == 2


def test_interrupted_save_is_never_picked(tmp_path):
    state = _state()
    with Checkpointer(tmp_path, keep=3) as ck:
        ck.save(1, state.replace(step=jnp.int32(1)))
        ck.save(2, state.replace(step=jnp.int32(2)))
    # What a crash in the middle of saving step 3 leaves: orbax's temporary directory.
    shutil.copytree(tmp_path / "2", tmp_path / "3.orbax-checkpoint-tmp-1700000000")
    (tmp_path / "3.orbax-checkpoint-tmp-1700000000" / "state" / "_METADATA").unlink()
    with Checkpointer(tmp_path, keep=3) as ck:
        assert ck.latest_step() == 2 and ck.all_steps() == [1, 2]
        restored, _, _ = ck.restore("last", state)
        assert int(restored.step) == 2
        ck.save(3, state.replace(step=jnp.int32(3)))  # the step can be written again
        assert ck.latest_step() == 3


def test_corrupt_or_missing_checkpoint_error_names_the_path(tmp_path):
    state = _state()
    with Checkpointer(tmp_path, keep=3) as ck:
        with pytest.raises(CheckpointError, match=str(tmp_path)):
            ck.restore("last", state)  # nothing saved yet
        with pytest.raises(CheckpointError, match="miou"):
            ck.restore("best", state)
        ck.save(1, state)
        ck.save(2, state)
        with pytest.raises(CheckpointError, match=str(tmp_path / "42")):
            ck.restore(42, state)
        with pytest.raises(CheckpointError, match="already exists|cannot save"):
            ck.save(2, state)
        for f in (tmp_path / "2" / "state").rglob("*"):
            if f.is_file() and "/d/" in str(f):  # the array data, not the metadata
                f.write_bytes(b"garbage")
        with pytest.raises(CheckpointError, match=str(tmp_path / "2")):
            ck.restore(2, state)
        (tmp_path / "1" / "loader" / "metadata").write_text("{not json")
        with pytest.raises(CheckpointError, match=str(tmp_path / "1")):
            ck.restore(1, state)


def test_target_mismatch_is_a_clear_error(tmp_path):
    with Checkpointer(tmp_path) as ck:
        ck.save(1, _state())
        wrong = _state().replace(batch_stats={"other": jnp.zeros(2)})
        with pytest.raises(CheckpointError, match=str(tmp_path / "1")):
            ck.restore(1, wrong)


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="keep"):
        Checkpointer(tmp_path, keep=0)
    with pytest.raises(ValueError, match="best_mode"):
        Checkpointer(tmp_path, best_mode="median")
    with Checkpointer(tmp_path) as ck, pytest.raises(ValueError, match="'last' or 'best'"):
        ck.restore("latest", _state())
    (tmp_path / "file").write_text("x")
    with pytest.raises(CheckpointError, match=str(tmp_path / "file")):
        Checkpointer(tmp_path / "file")


_RESHARD_SCRIPT = r"""
import sys
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from sfs_jax.checkpoint import Checkpointer

directory = sys.argv[1]
mesh = Mesh(np.asarray(jax.devices()), ("data",))
kernel = jnp.arange(32.0).reshape(8, 4)
state = {"kernel": jax.device_put(kernel, NamedSharding(mesh, P("data"))),
         "step": jax.device_put(jnp.int32(3), NamedSharding(mesh, P()))}
with Checkpointer(directory) as ck:
    ck.save(3, state)
    one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = {"kernel": jax.ShapeDtypeStruct((8, 4), jnp.float32, sharding=one),
              "step": jax.ShapeDtypeStruct((), jnp.int32, sharding=one)}
    restored, _, _ = ck.restore("last", target)
    assert restored["kernel"].sharding == one, restored["kernel"].sharding
    np.testing.assert_array_equal(restored["kernel"], kernel)
    replicated = {"kernel": jax.device_put(jnp.zeros((8, 4)), NamedSharding(mesh, P())),
                  "step": jnp.int32(0)}
    again, _, _ = ck.restore(3, replicated)
    assert again["kernel"].sharding.spec == P(), again["kernel"].sharding
    np.testing.assert_array_equal(again["kernel"], kernel)
    assert int(again["step"]) == 3
print("OK")
"""


def test_restore_onto_a_different_sharding(tmp_path):
    # Saved sharded over 2 (host) devices, restored onto one device and onto a replicated layout.
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=with_xla_flag("--xla_force_host_platform_device_count=2"))
    out = subprocess.run([sys.executable, "-c", _RESHARD_SCRIPT, str(tmp_path / "ck")], env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "OK" in out.stdout, out.stderr[-3000:]
