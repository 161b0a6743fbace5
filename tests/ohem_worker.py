"""Subprocess side of tests/test_parallel_ohem.py: OHEM under every parallel mode on all devices.

Run as ``python tests/ohem_worker.py OUT.json`` with ``XLA_FLAGS`` fixing the number of simulated
CPU devices. One train step of the tiny conv+BN+DCRM net of ``parallel_worker`` with
``train.loss='ohem'``, in float64, against two one-device references written here with a plain
sort (independent of ``losses``' bisection):

- per-device: the full-batch train-mode forward (BatchNorm statistics of the whole batch, which is
  what synchronised BatchNorm computes), then OHEM on each device's rows, the mean over devices;
- global: OHEM once over the whole batch (what 'jit' does).

The labels make the two differ: on half of the devices every label is the model's own argmax
(p(true) ≥ 1/C, never "hard" for ``ohem_thresh = 1/C``), so those devices fall back to their
``n_min`` largest losses, while the other devices keep their hard pixels.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import ml_collections  # noqa: E402
import numpy as np  # noqa: E402
import parallel_worker as w  # noqa: E402

from sfs_jax import parallel  # noqa: E402

SIZE, PER_DEVICE = 16, 1
THRESH, DIV, AUX_WEIGHT = 1.0 / w.NUM_CLASSES, 16, 0.4


def ohem_reference(logits: jax.Array, labels: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(loss, took the n_min fallback) by a sort, for one group of pixels."""
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), -1)
    valid = labels != 255
    nll = -jnp.take_along_axis(logp, jnp.where(valid, labels, 0)[..., None], -1)[..., 0]
    nll = jnp.where(valid, nll, 0.0).ravel()
    n_min = valid.sum() // DIV
    hard = valid.ravel() & (nll > -math.log(THRESH))
    top = jnp.sort(nll)[::-1]
    top_mean = jnp.sum(jnp.where(jnp.arange(nll.size) < n_min, top, 0.0)) / jnp.maximum(n_min, 1)
    hard_mean = jnp.sum(jnp.where(hard, nll, 0.0)) / jnp.maximum(hard.sum(), 1)
    fallback = hard.sum() < n_min
    return jnp.where(fallback, top_mean, hard_mean), fallback


def reference_grads(model, state, batch, devices: int | None):
    """Gradient of Σ heads OHEM on one device; ``devices=None``: one group (global OHEM)."""
    labels = jnp.asarray(batch["label"])

    def loss(params):
        (logits, aux), new = model.apply({"params": params, "batch_stats": state.batch_stats},
                                         batch["image"], train=True, mutable=["batch_stats"])
        groups = 1 if devices is None else devices
        per = labels.shape[0] // groups
        total, fallbacks = 0.0, []
        for d in range(groups):
            rows = slice(d * per, (d + 1) * per)
            main, fb = ohem_reference(logits[rows], labels[rows])
            aux_sum = sum(ohem_reference(a[rows], labels[rows])[0] for a in aux)
            total = total + main + AUX_WEIGHT * aux_sum
            fallbacks.append(fb)
        return total / groups, (new["batch_stats"], jnp.stack(fallbacks))

    (value, (stats, fallbacks)), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(
        state.params)
    return w.to_numpy((value, grads, stats, fallbacks))


def main(out: str) -> int:
    n = jax.device_count()
    tc = w.train_config(loss="ohem", ohem_thresh=THRESH, ohem_min_kept_div=DIV,
                        aux_weight=AUX_WEIGHT)
    tx = w.make_tx()
    model = w.make_model("tiny", None)
    state = w.random_state(model, tx, SIZE)
    batch = w.make_batches(1, n * PER_DEVICE, SIZE)[0]
    logits = jax.jit(lambda v, x: model.apply(v, x, train=True, mutable=["batch_stats"])[0][0])(
        {"params": state.params, "batch_stats": state.batch_stats}, batch["image"])
    easy = np.asarray(jnp.argmax(logits, -1), np.int32)
    half = n * PER_DEVICE // 2
    batch["label"][half:] = easy[half:]  # the second half of the devices: every label "easy"
    batch["label"][:, 0] = 255  # some ignored pixels everywhere

    per_dev = reference_grads(model, state, batch, n)
    global_ = reference_grads(model, state, batch, None)
    result = {"devices": n, "fallback_devices": [bool(x) for x in per_dev[3]],
              "global_fallback": bool(global_[3][0]),
              "per_device_vs_global_loss": abs(float(per_dev[0]) - float(global_[0]))
              / abs(float(global_[0])),
              "per_device_vs_global_grads": w.rel_diff(per_dev[1], global_[1])}
    for mode in parallel.MODES:
        pc = ml_collections.ConfigDict({"mode": mode, "grad_accum": 1})
        sharded_model = w.make_model("tiny", parallel.batch_norm_axis(pc))
        engine = parallel.create_engine(pc, model=sharded_model, tx=tx, train_config=tc,
                                        num_classes=w.NUM_CLASSES)
        s, m = engine.train_step(engine.put_state(state), engine.put_batch(batch),
                                 jax.random.key(0))
        got, m = w.to_numpy(engine.get_state(s)), w.to_numpy(m)
        ref = global_ if mode == "jit" else per_dev
        result[mode] = {"loss": abs(float(m["loss"]) - float(ref[0])) / abs(float(ref[0])),
                        "grads": w.rel_diff(got.opt_state[0].grads, ref[1]),
                        "batch_stats": w.rel_diff(got.batch_stats, ref[2]),
                        "step": int(got.step)}
    Path(out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
