"""sfs_jax.parallel: modes, layouts, gradient accumulation, checkpoints across device counts.

Multi-device checks run ``parallel_worker.py`` in a subprocess with eight simulated CPU devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=8``) so that this process keeps one device.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import parallel_worker as w
import pytest
from _xla import with_xla_flag

from sfs_jax import parallel
from sfs_jax.checkpoint import Checkpointer
from sfs_jax.losses import segmentation_loss

WORKER = Path(__file__).with_name("parallel_worker.py")
TOL = 1e-5

# Eight-device worker runs, keyed by the test that reads them. They start together (XLA compiles
# on one thread, so two processes use both cores of a small machine) as soon as the first of
# these tests runs, and only for the tests that were selected.
JOBS = {
    "test_modes_agree_with_one_device_tiny": (
        "modes", "--model", "tiny", "--grad-accum", "1,2", "--steps", "1", "--eval"),
    "test_modes_agree_with_one_device_bisenet": (
        "modes", "--model", "bisenet", "--modes", "shard_map", "--size", "32", "--steps", "1",
        "--x64"),
    "test_checkpoint_from_eight_devices_restores_on_one": (
        "save", "--modes", "jit,pmap", "--dir", "{tmp}"),
}


class Job:
    """One worker subprocess writing ``out`` (JSON)."""

    def __init__(self, tmp: Path, args: tuple[str, ...], devices: int = 8) -> None:
        self.tmp, self.out = tmp, tmp / "result.json"
        env = dict(os.environ, JAX_PLATFORMS="cpu",
                   XLA_FLAGS=with_xla_flag(f"--xla_force_host_platform_device_count={devices}"))
        args = tuple(a.format(tmp=tmp) for a in args)
        self.log = open(tmp / "log.txt", "w")  # noqa: SIM115 - closed in result()
        self.proc = subprocess.Popen([sys.executable, str(WORKER), args[0], str(self.out),
                                      *args[1:]], env=env, stdout=self.log,
                                     stderr=subprocess.STDOUT)

    def result(self, timeout: int = 1800) -> dict:
        try:
            self.proc.wait(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            self.log.close()
        assert self.proc.returncode == 0, (self.tmp / "log.txt").read_text()[-4000:]
        return json.loads(self.out.read_text())


@pytest.fixture(scope="module")
def jobs(request, tmp_path_factory) -> dict[str, Job]:
    selected = {item.originalname for item in request.session.items}
    started = {name: Job(tmp_path_factory.mktemp(name[5:25]), args)
               for name, args in JOBS.items() if name in selected}
    yield started
    for job in started.values():
        if job.proc.poll() is None:
            job.proc.kill()


def assert_agree(result: dict, tol: float = TOL) -> None:
    for key in ("loss", "grads", "params", "batch_stats"):
        assert result[key] <= tol, (key, result)
    # A sum over the devices instead of a mean would give a ratio of 8.
    assert abs(result["grad_norm_ratio"] - 1) <= tol, result


# -- eight devices ---------------------------------------------------------------------------------
def test_modes_agree_with_one_device_tiny(jobs):
    """conv+BN net + DCRM (random generator output layer), float32: jit, shard_map and pmap on
    eight devices against one device on the full batch, also with 2 micro-batches per device;
    evaluation of a batch of 3 (padded to 8 devices)."""
    r = jobs["test_modes_agree_with_one_device_tiny"].result()
    assert r["devices"] == 8
    for mode in parallel.MODES:
        for accum in (1, 2):
            assert_agree(r[f"{mode}/accum{accum}"])
        e = r[f"{mode}/accum1"]
        assert e["eval3_cm_equal"], mode
        assert e["eval3_pred_shape"] == [3, 16, 16]
        assert e["eval3_pred_agree"] == 1.0
        assert "data.batch_size" in e["indivisible_error"], e["indivisible_error"]


@pytest.mark.slow
def test_modes_agree_with_one_device_bisenet(jobs):
    """BiSeNet V1 + DCRM, one shard_map step on eight devices against one device, in float64:
    float32 BiSeNet is too sensitive to summation order for a 1e-5 comparison (reordering the
    batch rows on ONE device already moved some gradients by 1e-3: near-ties in max-pooling and
    E[x²]-E[x]² cancellation in BatchNorm). Measured once for all three modes in float64: ≤ 5e-9."""
    r = jobs["test_modes_agree_with_one_device_bisenet"].result()
    assert_agree(r["shard_map/accum1"])


def test_checkpoint_from_eight_devices_restores_on_one(jobs):
    job = jobs["test_checkpoint_from_eight_devices_restores_on_one"]
    info, tmp_path = job.result(), job.tmp
    tx = w.make_tx()
    for mode in ("jit", "pmap"):
        assert info[mode]["replicated"] and info[mode]["num_shard_devices"] == [8], info
        pc = ml_collections.ConfigDict({"mode": mode, "grad_accum": 1})
        model = w.make_model("tiny", parallel.batch_norm_axis(pc))
        engine = parallel.create_engine(pc, model=model, tx=tx, train_config=w.train_config(),
                                        num_classes=w.NUM_CLASSES)
        target = engine.get_state(engine.put_state(w.random_state(model, tx, 16, seed=5)))
        with Checkpointer(tmp_path / mode / "checkpoints") as ckpt:
            state, loader, meta = ckpt.restore("last", target)
        assert loader == {"position": 1} and meta["miou"] == 0.5
        expected = np.load(tmp_path / mode / "expected.npz")
        leaves = jax.tree_util.tree_leaves(state)
        assert len(leaves) == len(expected.files) == info[mode]["num_leaves"]
        for i, leaf in enumerate(leaves):
            assert leaf.sharding.device_set == {jax.devices()[0]}
            np.testing.assert_array_equal(np.asarray(leaf), expected[f"arr_{i}"])
        placed = engine.put_state(state)
        assert int(engine.get_state(placed).step) == 1


# -- one device ------------------------------------------------------------------------------------
def _engine(mode: str, model_name: str, grad_accum: int = 1):
    pc = ml_collections.ConfigDict({"mode": mode, "grad_accum": grad_accum})
    model = w.make_model(model_name, parallel.batch_norm_axis(pc))
    tx = w.make_tx()
    engine = parallel.create_engine(pc, model=model, tx=tx, train_config=w.train_config(),
                                    num_classes=w.NUM_CLASSES)
    return engine, model, tx


def _micro_grads_and_stats(model_name, state, batch, micro):
    """Independent reference: mean of per-micro-batch gradients, BatchNorm statistics threaded
    through the micro-batches one after another."""
    model = w.make_model(model_name, None)
    tc = w.train_config()

    def loss(params, stats, images, labels):
        (logits, aux), new = model.apply({"params": params, "batch_stats": stats}, images,
                                         train=True, mutable=["batch_stats"])
        return segmentation_loss(logits, aux, labels, tc)[0], new["batch_stats"]

    grad_fn = jax.jit(jax.grad(loss, has_aux=True))
    stats, grads = state.batch_stats, []
    size = len(batch["image"]) // micro
    for i in range(micro):
        g, stats = grad_fn(state.params, stats, batch["image"][i * size:(i + 1) * size],
                           batch["label"][i * size:(i + 1) * size])
        grads.append(g)
    return jax.tree_util.tree_map(lambda *g: sum(g) / micro, *grads), w.to_numpy(stats)


def test_grad_accum_equals_one_big_batch_without_batchnorm():
    """4 micro-batches of 3 and one batch of 12 give the same step when nothing couples samples."""
    engine, model, tx = _engine("jit", "tiny_nobn", grad_accum=4)
    state = w.random_state(model, tx, 16)
    batch = w.make_batches(1, 12, 16)[0]
    ref, ref_m = w.reference_run("tiny_nobn", state, [batch], tx=tx, tc=w.train_config())
    _, _, got, m = w.engine_run("tiny_nobn", "jit", state, [batch], tx=tx, tc=w.train_config(),
                                grad_accum=4)
    assert_agree(w.compare(got, m, ref, ref_m))


def test_grad_accum_with_batchnorm_updates_statistics_sequentially():
    """With BatchNorm, each micro-batch is normalised by its own statistics (so the gradient
    differs from one big batch) and the running statistics get one momentum update each."""
    _, model, tx = _engine("jit", "tiny", grad_accum=4)
    state = w.random_state(model, tx, 16)
    batch = w.make_batches(1, 12, 16)[0]
    _, _, got, m = w.engine_run("tiny", "jit", state, [batch], tx=tx, tc=w.train_config(),
                                grad_accum=4)
    grads, stats = _micro_grads_and_stats("tiny", state, batch, 4)
    assert w.rel_diff(got.opt_state[0].grads, grads) <= TOL
    assert w.rel_diff(got.batch_stats, stats) <= TOL
    big, _ = w.reference_run("tiny", state, [batch], tx=tx, tc=w.train_config())
    assert w.rel_diff(got.opt_state[0].grads, big.opt_state[0].grads) > 1e-3
    assert w.rel_diff(got.batch_stats, big.batch_stats) > 1e-3  # 4 momentum steps, not 1


@pytest.mark.parametrize("mode", parallel.MODES)
def test_state_layout_round_trip(mode):
    engine, model, tx = _engine(mode, "tiny")
    state = w.random_state(model, tx, 16)
    placed = engine.put_state(state)
    lead = jax.tree_util.tree_leaves(placed.params)[0].shape
    assert lead == ((1,) if mode == "pmap" else ()) + jax.tree_util.tree_leaves(
        state.params)[0].shape
    back = engine.get_state(placed)
    for a, b in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(state),
                    strict=True):
        assert a.shape == b.shape
        np.testing.assert_array_equal(np.asarray(a), b)
    batch = engine.put_batch({**w.make_batches(1, 2, 16)[0], "name": ["a", "b"]})
    assert sorted(batch) == ["image", "label"]
    assert batch["image"].shape == ((1, 2) if mode == "pmap" else (2,)) + (16, 16, 3)


def test_train_step_refuses_bad_grad_accum():
    engine, model, tx = _engine("jit", "tiny", grad_accum=4)
    state = engine.put_state(w.random_state(model, tx, 16))
    with pytest.raises(ValueError, match=r"parallel\.grad_accum=4 must divide"):
        engine.train_step(state, engine.put_batch(w.make_batches(1, 6, 16)[0]),
                          jax.random.key(0))


def test_model_axis_must_match_mode():
    pc = ml_collections.ConfigDict({"mode": "shard_map", "grad_accum": 1})
    with pytest.raises(ValueError, match="axis_name='data'"):
        parallel.create_engine(pc, model=w.make_model("tiny", None), tx=w.make_tx(),
                               train_config=w.train_config(), num_classes=w.NUM_CLASSES)


# -- configuration and start-up --------------------------------------------------------------------
def test_settings_and_batch_checks():
    cfg = lambda **kw: ml_collections.ConfigDict({"mode": "jit", "grad_accum": 1, **kw})
    assert parallel.parallel_settings(cfg(mode="pmap", grad_accum=3)) == ("pmap", 3)
    assert parallel.batch_norm_axis(cfg()) is None
    assert parallel.batch_norm_axis(cfg(mode="shard_map")) == "data"
    with pytest.raises(ValueError, match="parallel.mode"):
        parallel.parallel_settings(cfg(mode="dp"))
    with pytest.raises(ValueError, match="parallel.grad_accum"):
        parallel.parallel_settings(cfg(grad_accum=0))
    assert parallel.per_device_batch(12, 4, 3) == 3
    with pytest.raises(ValueError, match=r"global batch 12 \(data.batch_size\).*8 devices"):
        parallel.per_device_batch(12, 8)
    with pytest.raises(ValueError, match=r"parallel.grad_accum=2 must divide the per-device"):
        parallel.per_device_batch(12, 4, 2)
    mesh = parallel.make_mesh()
    assert mesh.axis_names == ("data",) and mesh.size == jax.device_count()
    assert str(mesh.axis_types[0]).lower().endswith("auto")


@pytest.mark.parametrize("env, expected", [
    ({}, None),
    ({"SLURM_NTASKS": "4", "SLURM_JOB_ID": "1"}, None),  # inside sbatch, outside srun
    ({"SLURM_NTASKS": "4", "SLURM_STEP_NODELIST": "n[1-2]"}, {}),
    ({"SLURM_NTASKS": "4", "SLURM_STEP_NUM_TASKS": "1", "SLURM_STEP_NODELIST": "n1"}, None),
    ({"OMPI_COMM_WORLD_SIZE": "2"}, {}),
    ({"OMPI_COMM_WORLD_SIZE": "1"}, None),
    ({"TPU_WORKER_HOSTNAMES": "t0,t1"}, {}),
    ({"SFS_DISTRIBUTED": "1"}, {}),
    ({"SFS_DISTRIBUTED": "0", "OMPI_COMM_WORLD_SIZE": "2"}, None),
    ({"SFS_COORDINATOR": "10.0.0.1:1234", "SFS_NUM_PROCESSES": "2", "SFS_PROCESS_ID": "1"},
     {"coordinator_address": "10.0.0.1:1234", "num_processes": 2, "process_id": 1}),
    ({"SFS_COORDINATOR": "h:1", "SFS_NUM_PROCESSES": "2", "SFS_PROCESS_ID": "0",
      "SFS_LOCAL_DEVICE_IDS": "0,1"},
     {"coordinator_address": "h:1", "num_processes": 2, "process_id": 0,
      "local_device_ids": [0, 1]}),
])
def test_distributed_settings(env, expected):
    assert parallel.distributed_settings(env) == expected


@pytest.mark.parametrize("env, message", [
    ({"SFS_COORDINATOR": "host"}, "host:port"),
    ({"SFS_COORDINATOR": "h:1", "SFS_NUM_PROCESSES": "2"}, "SFS_PROCESS_ID is not"),
    ({"SFS_COORDINATOR": "h:1", "SFS_NUM_PROCESSES": "2", "SFS_PROCESS_ID": "2"}, r"\[0, "),
    ({"SFS_COORDINATOR": "h:1", "SFS_NUM_PROCESSES": "two", "SFS_PROCESS_ID": "0"},
     "SFS_NUM_PROCESSES='two'"),
])
def test_distributed_settings_errors(env, message):
    with pytest.raises(ValueError, match=message):
        parallel.distributed_settings(env)


def test_initialize_distributed_single_process_is_a_no_op():
    assert parallel.initialize_distributed({}) is False
    assert jax.process_count() == 1


def test_interleave_micro_matches_worker_order():
    x = jnp.arange(16)
    got = np.asarray(parallel._interleave_micro(x, 4, 2))
    np.testing.assert_array_equal(got, w.micro_order(16, 4, 2))
    assert set(got[:8]) == {0, 1, 4, 5, 8, 9, 12, 13}  # micro-batch 0: half of each device's rows
