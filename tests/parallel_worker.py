"""Subprocess side of tests/test_parallel.py and tests/test_multihost.py.

Run as ``python tests/parallel_worker.py COMMAND OUT.json [--key value ...]`` in a process whose
``XLA_FLAGS`` fixes the number of simulated CPU devices (the pytest process keeps one). Every
command writes a JSON (and, where arrays are needed, an ``.npz`` beside it) for the test to check.

Commands:
- ``modes``: one or more train steps of a model in each parallel mode on all devices, against one
  device holding the full batch (a plain ``jit`` of ``step.train_step``), plus evaluation batches;
  reports relative differences of loss, gradients, parameters and BatchNorm statistics.
- ``save``: train one step on all devices and save ``engine.get_state`` with the Checkpointer.
- ``multihost``: join a ``jax.distributed`` job (``SFS_*`` environment) and train on this
  process's rows of the global batch.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from sfs_jax import parallel
from sfs_jax import step as step_lib
from sfs_jax.config import base_config
from sfs_jax.models import DCRMConfig, SegmentationModel, create
from sfs_jax.models.layers import ConvBNReLU, conv

NUM_CLASSES = 5


class TinyNet(nn.Module):
    """A net that follows the model contract: ``(x_normalised, train) -> (logits, (aux,))``."""

    num_classes: int
    use_bn: bool = True
    axis_name: str | None = None
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, train=False):
        kw = dict(axis_name=self.axis_name, dtype=self.dtype)
        if self.use_bn:
            x = ConvBNReLU(8, name="stem", **kw)(x, train)
            x = ConvBNReLU(8, strides=2, name="down", **kw)(x, train)
        else:
            x = nn.relu(conv(8, 3, use_bias=True, dtype=self.dtype, name="stem")(x))
            x = nn.relu(conv(8, 3, strides=2, use_bias=True, dtype=self.dtype, name="down")(x))
        logits = conv(self.num_classes, 1, use_bias=True, dtype=self.dtype, name="head")(x)
        aux = conv(self.num_classes, 1, use_bias=True, dtype=self.dtype, name="aux")(x)
        return logits, (aux,)


def compute_dtype() -> Any:
    """float64 when the process runs with ``jax_enable_x64`` (``--x64``), else float32."""
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


def make_model(name: str, axis_name: str | None, num_classes: int = NUM_CLASSES) -> nn.Module:
    """'tiny' (conv+BN net + DCRM with a BN'd generator), 'tiny_nobn' (no BatchNorm anywhere) or
    'bisenet' (BiSeNet V1 + DCRM)."""
    dtype = compute_dtype()
    if name == "bisenet":
        return create("bisenet", num_classes, axis_name=axis_name, width=32, dtype=dtype,
                      dcrm={"pool": 4, "hidden": (16,)})
    use_bn = name == "tiny"
    dcrm = DCRMConfig(pool=4, hidden=(8,) if use_bn else ())
    return SegmentationModel(net=TinyNet(num_classes, use_bn=use_bn, axis_name=axis_name,
                                         dtype=dtype),
                             num_classes=num_classes, dcrm=dcrm, axis_name=axis_name, dtype=dtype)


class RecordState(NamedTuple):
    grads: Any


def record_grads() -> optax.GradientTransformation:
    """Pass updates through, keeping the incoming (averaged) gradients in the optimiser state."""
    return optax.GradientTransformation(
        lambda params: RecordState(jax.tree_util.tree_map(jnp.zeros_like, params)),
        lambda updates, state, params=None: (updates, RecordState(updates)))


def make_tx() -> optax.GradientTransformation:
    return optax.chain(record_grads(), optax.sgd(0.05, momentum=0.9))


def train_config(**overrides) -> ml_collections.ConfigDict:
    # Plain cross-entropy: OHEM picks pixels per device under shard_map/pmap (documented).
    return ml_collections.ConfigDict({**base_config().train.to_dict(), "loss": "ce",
                                      "aux_weight": 0.4, **overrides})


def random_state(model: nn.Module, tx: optax.GradientTransformation, size: int, seed: int = 0
                 ) -> step_lib.TrainState:
    """A train state with random values everywhere (DCRM's zero-initialised last layer included),
    built from ``jax.eval_shape`` so that no initialisation is compiled."""
    abstract = jax.eval_shape(functools.partial(step_lib.create_train_state, model=model, tx=tx,
                                                image_shape=(1, size, size, 3)),
                              jax.random.key(0))
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        name = str(getattr(path[-1], "key", path[-1]))
        shape = leaf.shape
        if name == "kernel" or len(shape) >= 2:
            value = rng.normal(0, 1 / np.sqrt(np.prod(shape[:-1])), shape)
        elif name in ("scale", "var"):
            value = 1 + 0.2 * rng.random(shape)
        else:
            value = 0.1 * rng.normal(size=shape)
        return np.asarray(value, compute_dtype())

    params = jax.tree_util.tree_map_with_path(fill, abstract.params)
    stats = jax.tree_util.tree_map_with_path(fill, abstract.batch_stats)
    # NumPy leaves: every put_state makes fresh device buffers, which the steps may donate.
    return to_numpy(step_lib.TrainState(step=jnp.zeros((), jnp.int32), params=params,
                                        batch_stats=stats, opt_state=tx.init(params)))


def make_batches(count: int, batch: int, size: int, seed: int = 1) -> list[dict[str, np.ndarray]]:
    """Random batches whose images differ in brightness and contrast: uniform noise gives every
    image the same global statistics, so a BatchNorm after global pooling would see a near-zero
    variance, and float32 cancellation in E[x²] - E[x]² would swamp the comparison."""
    rng = np.random.default_rng(seed)

    def images():
        base = rng.uniform(30, 220, (batch, 1, 1, 3))
        contrast = rng.uniform(10, 80, (batch, 1, 1, 1))
        noise = rng.normal(size=(batch, size, size, 3))
        return np.clip(base + contrast * noise, 0, 255).astype(np.uint8)

    return [{"image": images(),
             "label": rng.integers(0, NUM_CLASSES, (batch, size, size)).astype(np.int32)}
            for _ in range(count)]


def micro_order(batch: int, devices: int, grad_accum: int) -> np.ndarray:
    """Row order of the full batch whose contiguous ``grad_accum`` slices are the micro-batches
    the devices run: slice i = the i-th part of every device's share."""
    rows = np.arange(batch).reshape(devices, grad_accum, -1)
    return rows.transpose(1, 0, 2).reshape(-1)


def to_numpy(tree: Any) -> Any:
    return jax.tree_util.tree_map(lambda x: np.asarray(jax.device_get(x)), tree)


def rel_diff(a: Any, b: Any) -> float:
    """max over leaves of max|a - b| / max|b| (the reference is b)."""
    worst = 0.0
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        worst = max(worst, float(np.abs(x - y).max() / max(np.abs(y).max(), 1e-30)))
    return worst


def worst_leaves(a: Any, b: Any, count: int = 4) -> list[tuple[str, float, float]]:
    """The leaves with the largest relative difference: (path, rel, max|b|), for failure reports."""
    rows = []
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves(b),
                            strict=True):
        scale = float(np.abs(y).max())
        rows.append((jax.tree_util.keystr(path), rel_diff(x, y), scale))
    return sorted(rows, key=lambda r: -r[1])[:count]


def global_norm(tree: Any) -> float:
    return float(np.sqrt(sum(np.sum(np.asarray(x, np.float64) ** 2)
                             for x in jax.tree_util.tree_leaves(tree))))


def reference_run(model_name: str, state: step_lib.TrainState, batches: list, *, tx, tc,
                  grad_accum: int = 1, devices: int = 1) -> tuple[Any, list[dict]]:
    """One device, full batch: a plain jit of ``step.train_step`` (no parallel code)."""
    model = make_model(model_name, None)
    fn = jax.jit(functools.partial(step_lib.train_step, model=model, tx=tx, train_config=tc,
                                   grad_accum=grad_accum))
    state = jax.device_put(state, jax.devices()[0])
    metrics = []
    for i, b in enumerate(batches):
        order = micro_order(len(b["image"]), devices, grad_accum)
        state, m = fn(state, {k: v[order] for k, v in b.items()}, jax.random.key(100 + i))
        metrics.append(to_numpy(m))
    return to_numpy(state), metrics


def engine_run(model_name: str, mode: str, state: step_lib.TrainState, batches: list, *, tx, tc,
               grad_accum: int = 1, mesh=None) -> tuple[parallel.Engine, Any, Any, list[dict]]:
    pc = ml_collections.ConfigDict({"mode": mode, "grad_accum": grad_accum})
    model = make_model(model_name, parallel.batch_norm_axis(pc))
    engine = parallel.create_engine(pc, model=model, tx=tx, train_config=tc,
                                    num_classes=NUM_CLASSES, mesh=mesh)
    s = engine.put_state(state)
    metrics = []
    for i, b in enumerate(batches):
        s, m = engine.train_step(s, engine.put_batch(b), jax.random.key(100 + i))
        metrics.append(to_numpy(m))
    return engine, s, to_numpy(engine.get_state(s)), metrics


def compare(state: Any, metrics: list, ref_state: Any, ref_metrics: list) -> dict[str, float]:
    return {
        "loss": rel_diff([m["loss"] for m in metrics], [m["loss"] for m in ref_metrics]),
        "grads": rel_diff(state.opt_state[0].grads, ref_state.opt_state[0].grads),
        "params": rel_diff(state.params, ref_state.params),
        "batch_stats": rel_diff(state.batch_stats, ref_state.batch_stats),
        "grad_norm_ratio": global_norm(state.opt_state[0].grads)
        / global_norm(ref_state.opt_state[0].grads),
        "step": int(state.step),
        "worst_grads": worst_leaves(state.opt_state[0].grads, ref_state.opt_state[0].grads),
    }


def reference_eval(model_name: str, state: Any, batch: dict) -> tuple[np.ndarray, np.ndarray]:
    """Predictions and a NumPy confusion matrix on one device."""
    model = make_model(model_name, None)
    logits = jax.jit(lambda v, x: model.apply(v, x, train=False))(
        {"params": state.params, "batch_stats": state.batch_stats}, batch["image"])
    pred = np.asarray(jnp.argmax(logits, -1))
    labels = batch["label"].ravel()
    valid = labels != 255
    cm = np.bincount(labels[valid] * NUM_CLASSES + pred.ravel()[valid],
                     minlength=NUM_CLASSES ** 2).reshape(NUM_CLASSES, NUM_CLASSES)
    return cm, pred


def cmd_modes(args: argparse.Namespace) -> dict:
    """For each ``--grad-accum`` value k (global batch ``--batch`` × k) and each mode: a train step
    on all devices against one device; with ``--eval`` also evaluation batches."""
    tc, tx = train_config(), make_tx()
    n = jax.device_count()
    state = random_state(make_model(args.model, None), tx, args.size)
    out: dict[str, Any] = {"devices": n}
    for accum in (int(k) for k in args.grad_accum.split(",")):
        batches = make_batches(args.steps, args.batch * accum, args.size)
        ref_state, ref_metrics = reference_run(args.model, state, batches, tx=tx, tc=tc,
                                               grad_accum=accum, devices=n)
        for mode in args.modes.split(","):
            engine, s, got, metrics = engine_run(args.model, mode, state, batches, tx=tx, tc=tc,
                                                 grad_accum=accum)
            result = compare(got, metrics, ref_state, ref_metrics)
            if args.eval and accum == 1:
                result.update(check_eval(args.model, engine, s, ref_state, batches[0]))
                try:  # a global batch of 12 does not divide 8 devices
                    engine.train_step(s, engine.put_batch(
                        {k: v[:12] for k, v in make_batches(1, 12, args.size)[0].items()}),
                        jax.random.key(0))
                    result["indivisible_error"] = ""
                except ValueError as e:
                    result["indivisible_error"] = str(e)
            out[f"{mode}/accum{accum}"] = result
    return out


def check_eval(model_name: str, engine: parallel.Engine, s: Any, ref_state: Any,
               batch: dict) -> dict[str, Any]:
    """``engine.eval_step`` on 3 rows (padded to the devices; the unpadded path is exercised by
    the multi-host test) against the one-device predictions and a NumPy confusion matrix; some
    pixels are ignored."""
    labels = batch["label"].copy()
    labels[:, :2] = 255
    result: dict[str, Any] = {}
    for rows in (3,):
        b = {"image": batch["image"][:rows], "label": labels[:rows]}
        cm, pred = engine.eval_step(s, engine.put_batch(b))
        ref_cm, ref_pred = reference_eval(model_name, ref_state, b)
        pred = np.asarray(jax.device_get(pred))
        result[f"eval{rows}_cm_equal"] = bool(np.array_equal(np.asarray(jax.device_get(cm)),
                                                             ref_cm))
        result[f"eval{rows}_pred_shape"] = list(pred.shape)
        result[f"eval{rows}_pred_agree"] = (float((pred == ref_pred).mean())
                                            if pred.shape == ref_pred.shape else 0.0)
    return result


def cmd_save(args: argparse.Namespace) -> dict:
    """Per mode: train a step on all devices, save ``get_state`` under ``--dir/MODE`` with the
    Checkpointer and the same leaves as ``expected.npz`` beside it."""
    from sfs_jax.checkpoint import Checkpointer

    tc, tx = train_config(), make_tx()
    state = random_state(make_model(args.model, None), tx, args.size)
    batches = make_batches(1, args.batch, args.size)
    out: dict[str, Any] = {"devices": jax.device_count()}
    for mode in args.modes.split(","):
        engine, s, _, _ = engine_run(args.model, mode, state, batches, tx=tx, tc=tc)
        single = engine.get_state(s)
        folder = Path(args.dir) / mode
        with Checkpointer(folder / "checkpoints") as ckpt:
            ckpt.save(1, single, loader_state={"position": 1}, metrics={"miou": 0.5})
        leaves = jax.tree_util.tree_leaves(single)
        np.savez(folder / "expected.npz", *to_numpy(leaves))
        out[mode] = {"num_leaves": len(leaves),
                     "replicated": all(x.sharding.is_fully_replicated for x in leaves),
                     "num_shard_devices": sorted({len(x.sharding.device_set) for x in leaves})}
    return out


def cmd_multihost(args: argparse.Namespace) -> dict:
    try:
        joined = parallel.initialize_distributed()
    except Exception as e:  # the test skips only when gloo itself is missing
        if "gloo" in str(e).lower():
            print(f"GLOO_UNAVAILABLE: {e}", flush=True)
            raise SystemExit(3) from e
        raise
    p, count = jax.process_index(), jax.process_count()
    tc, tx = train_config(), make_tx()
    state = random_state(make_model(args.model, None), tx, args.size)
    batches = make_batches(args.steps, args.batch, args.size)
    local = args.batch // count
    arrays: dict[str, np.ndarray] = {}
    out: dict[str, Any] = {"joined": joined, "process_index": p, "process_count": count,
                           "devices": jax.device_count(), "local_devices": jax.local_device_count()}
    for mode in args.modes.split(","):
        pc = ml_collections.ConfigDict({"mode": mode, "grad_accum": int(args.grad_accum)})
        model = make_model(args.model, parallel.batch_norm_axis(pc))
        engine = parallel.create_engine(pc, model=model, tx=tx, train_config=tc,
                                        num_classes=NUM_CLASSES)
        s = engine.put_state(state)
        finite = jnp.array(True)  # the trainer's NaN guard, on global metrics
        losses = []
        for i, b in enumerate(batches):
            mine = {k: v[p * local:(p + 1) * local] for k, v in b.items()}
            s, m = engine.train_step(s, engine.put_batch(mine), jax.random.key(100 + i))
            finite = finite & jnp.isfinite(m["loss"]) & jnp.isfinite(m["grad_norm"])
            losses.append(float(jax.device_get(m)["loss"]))
        eval_batch = {k: v[p * local:(p + 1) * local] for k, v in batches[0].items()}
        cm, pred = engine.eval_step(s, engine.put_batch(eval_batch))
        single = to_numpy(engine.get_state(s))
        out[mode] = {"finite": bool(jax.device_get(finite)), "losses": losses,
                     "step": int(single.step)}
        for j, leaf in enumerate(jax.tree_util.tree_leaves((single.params, single.batch_stats))):
            arrays[f"{mode}/{j}"] = leaf
        arrays[f"{mode}/cm"] = np.asarray(jax.device_get(cm))
        arrays[f"{mode}/pred"] = np.asarray(jax.device_get(pred))
    np.savez(Path(args.out).with_suffix(".npz"), **arrays)
    return out


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("command", choices=("modes", "save", "multihost"))
    parser.add_argument("out")
    parser.add_argument("--model", default="tiny")
    parser.add_argument("--modes", default="jit,shard_map,pmap")
    parser.add_argument("--size", type=int, default=16)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--grad-accum", default="1", help="comma-separated (modes)")
    parser.add_argument("--eval", action="store_true")
    parser.add_argument("--dir", default="")
    parser.add_argument("--x64", action="store_true", help="compute in float64")
    args = parser.parse_args(argv)
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    result = {"modes": cmd_modes, "save": cmd_save, "multihost": cmd_multihost}[args.command](args)
    Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
