"""The DCRM probe on cached scores: a trained vanilla net's logits computed once, DCRM variants
trained on them alone (the cheap form of ``experiments/dcrm_probe.py``).

The vanilla network (``--workdir``, its best checkpoint) runs once, in inference mode, over
``--train-scenes`` training scenes and ``--val-scenes`` val scenes of its own config; its float
scores are kept (float16 on the host). Each variant (``DCRM``, ``no_asn``, ``conv``, ``pooled``) is
then trained for ``--steps`` steps on batches of those scores with the run's loss and optimiser
(``train.*`` of the workdir's config, ``--lr`` aside), seed by seed, and scored on the val scores.
Before = the frozen net itself (DCRM starts as the identity). The frozen net is the same for all
variants and seeds; only DCRM's initialisation and the batch order change with the seed. Each
run writes ``OUT/<variant>/seed=N/eval.json`` (the workdir contract), ``OUT/before/eval.json``
the frozen net's, so that

    python -m sfs_jax.benchmarks.dcrm_probe --workdir workdirs/probe/vanilla --out OUT
    python -m sfs_jax.studies.stats OUT --baseline before --baseline-eval OUT/before/eval.json

tabulates the paired differences. Prints one JSON object last (every run, with wall times).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from sfs_jax import config as config_lib
from sfs_jax import data as data_lib
from sfs_jax import evaluation, files, losses, metrics, optim, run
from sfs_jax.models.dcrm import DCRM

VARIANTS = {
    "DCRM": {"filter": "dynamic", "asn": True},
    "no_asn": {"filter": "dynamic", "asn": False},
    "conv": {"filter": "conv", "asn": True},
    "pooled": {"filter": "static", "asn": True},
}


def frozen_scores(r: run.Run, split: str, count: int, batch: int = 8
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The frozen net's logits (float16, N×H×W×C) and labels (uint8) on ``count`` scenes."""
    source = data_lib.build_source(r.config.data, split)
    apply = jax.jit(lambda v, x: r.model.apply(v, x, train=False))
    variables = {"params": r.state.params, "batch_stats": r.state.batch_stats}
    zs, ys = [], []
    for start in range(0, count, batch):
        items = [source[i] for i in range(start, min(start + batch, count))]
        x = np.stack([it["image"] for it in items])
        zs.append(np.asarray(apply(variables, x), np.float16))
        ys.append(np.stack([it["label"] for it in items]))
    return np.concatenate(zs), np.concatenate(ys)


def evaluate(apply_fn: Any, z: np.ndarray, y: np.ndarray, names: Sequence[str],
             batch: int = 8) -> dict[str, Any]:
    c = len(names)
    cm = np.zeros((c, c), np.int64)
    for s in range(0, len(z), batch):
        pred = jnp.argmax(apply_fn(jnp.asarray(z[s:s + batch], jnp.float32)), -1)
        cm += np.asarray(metrics.confusion_matrix(pred, jnp.asarray(y[s:s + batch], jnp.int32), c))
    return {**metrics.summarize(cm, names), "num_images": int(len(z))}


def train_variant(variant: str, seed: int, train: tuple[np.ndarray, np.ndarray],
                  val: tuple[np.ndarray, np.ndarray], train_config: Any, names: Sequence[str],
                  batch: int, crop: tuple[int, int] | None = None) -> dict[str, Any]:
    start = time.perf_counter()
    zt, yt = train
    c = zt.shape[-1]
    module = DCRM(c, conv_kernel=3, **VARIANTS[variant])
    variables = module.init(jax.random.key(seed), jnp.zeros((1, *zt.shape[1:]), jnp.float32))
    params, stats = variables["params"], variables.get("batch_stats", {})
    tx = optim.make_optimizer(train_config)
    opt_state = tx.init(params)

    @jax.jit
    def step(params, stats, opt_state, z, y):
        def loss_fn(p):
            out, mut = module.apply({"params": p, "batch_stats": stats}, z, train=True,
                                    mutable=["batch_stats"])
            loss, _ = losses.segmentation_loss(out, (), y, train_config)
            return loss, mut.get("batch_stats", {})

        (loss, new_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), new_stats, opt_state, loss

    rng = np.random.default_rng([seed, 11])
    order = np.concatenate([rng.permutation(len(zt)) for _ in range(
        -(-int(train_config.steps) * batch // len(zt)))])
    losses_seen = []
    for k in range(int(train_config.steps)):
        idx = np.sort(order[k * batch:(k + 1) * batch])
        zb, yb = zt[idx], yt[idx]
        if crop:  # one random window per batch: cheaper steps, DCRM is still scored whole
            y0 = rng.integers(0, zt.shape[1] - crop[0] + 1)
            x0 = rng.integers(0, zt.shape[2] - crop[1] + 1)
            zb = zb[:, y0:y0 + crop[0], x0:x0 + crop[1]]
            yb = yb[:, y0:y0 + crop[0], x0:x0 + crop[1]]
        params, stats, opt_state, loss = step(params, stats, opt_state,
                                              jnp.asarray(zb, jnp.float32),
                                              jnp.asarray(yb, jnp.int32))
        losses_seen.append(float(loss))
    trained = {"params": params, "batch_stats": stats}
    apply_fn = jax.jit(lambda z: module.apply(trained, z, train=False))
    result = evaluate(apply_fn, *val, names)
    result["wall_s"] = time.perf_counter() - start
    result["loss_first_last"] = [losses_seen[0], float(np.mean(losses_seen[-10:]))]
    return result


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workdir", required=True, help="a trained vanilla run")
    p.add_argument("--out", required=True)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    p.add_argument("--train-scenes", type=int, default=256)
    p.add_argument("--val-scenes", type=int, default=64)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=0.01)
    p.add_argument("--crop", default="", help="HxW: train DCRM on random windows of the scores")
    args = p.parse_args(argv)
    out = Path(args.out)
    crop = tuple(int(v) for v in args.crop.lower().split("x")) if args.crop else None
    t0 = time.perf_counter()
    r = run.load_run(args.workdir)
    names = list(r.class_table.names)
    train = frozen_scores(r, "train", args.train_scenes)
    val = frozen_scores(r, "val", args.val_scenes)
    cache_s = time.perf_counter() - t0
    before = evaluate(lambda z: z, *val, names)
    files.write_text_atomic(out / "before" / "eval.json", json.dumps(before, indent=1))
    train_config = config_lib.apply_overrides(r.config, {
        "train.steps": args.steps, "train.warmup": min(20, args.steps - 1),
        "train.lr": args.lr, "train.aux_weight": 0.0}).train
    runs = []
    for seed in args.seeds:  # every variant of a seed before the next seed: stops leave pairs
        for variant in args.variants:
            path = out / variant / f"seed={seed}" / "eval.json"
            if path.is_file():
                result = json.loads(path.read_text())
            else:
                result = train_variant(variant, seed, train, val, train_config, names,
                                       args.batch, crop)
                files.write_text_atomic(path, json.dumps(result, indent=1))
            runs.append({"variant": variant, "seed": seed, **result})
            print(f"{variant} seed {seed}: mIoU {evaluation.percent(result['miou'])} "
                  f"trav curb {evaluation.percent(result['iou'].get('Traversable curb'))} "
                  f"non-trav curb {evaluation.percent(result['iou'].get('Non-traversable curb'))} "
                  f"({result.get('wall_s', 0):.0f} s)", flush=True)
    print(json.dumps({"workdir": args.workdir, "cache_s": cache_s, "before": before,
                      "steps": args.steps, "batch": args.batch, "lr": args.lr,
                      "crop": list(crop) if crop else None,
                      "train_scenes": args.train_scenes, "val_scenes": args.val_scenes,
                      "runs": runs}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
