"""Per-shape timing of a network's convolutions, forward + backward, in every formulation.

``python -m sfs_jax.benchmarks.conv_grads [--model bisenet] [--batch 8 --height 128 --width 192]``

Traces one training forward of the network to collect its convolution shapes (with their
multiplicity), then times ``jax.grad`` of each distinct shape (a random cotangent, both the
input and the kernel gradient) in rotating rounds under each formulation of
``models.conv``: XLA's convolution and its autodiff backward (``xla``), the im2col forward with
autodiff (``im2col``), the matmul VJP with per-tap dW over the whole map and either input
gradient (``taps_xla``, ``taps_col2im``) or the chosen one (``taps``), the matmul VJP as
shipped (``matmul_grads``: dW in bands of output rows where
:func:`~sfs_jax.models.conv.choose_weight_grad` says so, dx as
:func:`~sfs_jax.models.conv.choose_input_grad` says; against ``taps`` it is the bands alone),
and the default (``auto``: ``matmul_grads`` except where
:func:`~sfs_jax.models.conv.choose_grads` leaves the convolution to XLA on this CPU).
``--dcrm`` adds DCRM's convolutions.
The last line is one JSON object: per shape the median ms of each, and the sum over the network
weighted by multiplicity.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import statistics
import sys
from collections.abc import Sequence
from typing import Any
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np

from sfs_jax.models import conv as conv_lib

VARIANTS = ("xla", "im2col", "taps_xla", "taps_col2im", "taps", "matmul_grads", "auto")


def network_convs(model_name: str, batch: int, height: int, width: int,
                  dcrm: bool = False) -> collections.Counter:
    """The convolution shapes of one training forward of ``model_name``, with multiplicity."""
    from sfs_jax import config as config_lib
    from sfs_jax import models

    cfg = config_lib.base_config()
    cfg.model.name = model_name
    cfg.model.dcrm.enabled = dcrm
    model = models.create_from_config(cfg.model, 11)
    images = jnp.zeros((batch, height, width, 3), jnp.uint8)
    with conv_lib.record_convs() as found:
        jax.eval_shape(lambda: model.init_with_output(jax.random.key(0), images, train=True))
    return collections.Counter(found)


def grad_fn(shape: tuple, variant: str) -> Any:
    """A jitted ``(x, k, ct) -> (dx, dk)`` for one convolution shape under ``variant``."""
    _, _, strides, padding, dilation, groups = shape
    method = {"xla": "xla", "im2col": "im2col", "auto": "auto"}.get(variant, "matmul_grads")
    patches = []
    if variant.startswith("taps"):
        patches.append(mock.patch.object(conv_lib, "choose_weight_grad", lambda *a: 0))
    if variant.startswith("taps_"):
        choose = variant.split("_")[1]
        patches.append(mock.patch.object(conv_lib, "choose_input_grad", lambda *a: choose))

    def loss(x, k, ct):
        return jnp.vdot(conv_lib.conv2d(x, k, strides, padding, dilation, groups), ct)

    grad = jax.grad(loss, argnums=(0, 1))
    with conv_lib.conv_method(method), contextlib.ExitStack() as stack:
        for patch in patches:
            stack.enter_context(patch)
        x_shape, k_shape = shape[0], shape[1]
        args = (jnp.zeros(x_shape), jnp.zeros(k_shape))
        out = jax.eval_shape(lambda x, k: conv_lib.conv2d(x, k, strides, padding, dilation,
                                                          groups), *args)
        rng = np.random.default_rng(0)
        x = jnp.asarray(rng.standard_normal(x_shape), jnp.float32)
        k = jnp.asarray(rng.standard_normal(k_shape), jnp.float32)
        ct = jnp.asarray(rng.standard_normal(out.shape), jnp.float32)
        compiled = jax.jit(grad).lower(x, k, ct).compile()
    return lambda: jax.block_until_ready(compiled(x, k, ct))


def time_shapes(shapes: collections.Counter, rounds: int) -> list[dict[str, Any]]:
    from sfs_jax.benchmarks.torch_compare import rotate_rounds

    rows = []
    for shape, count in shapes.items():
        if shape[5] != 1:
            continue
        fns = {v: grad_fn(shape, v) for v in VARIANTS}
        times = rotate_rounds(fns, rounds, warmup=1)
        med = {v: round(statistics.median(t), 3) for v, t in times.items()}
        rows.append({"x": shape[0], "kernel": shape[1], "strides": shape[2], "count": count,
                     "median_ms": med, "best": min(med, key=med.get)})
        print(f"{shape[0]} k{shape[1]} s{shape[2]} ×{count}: "
              + ", ".join(f"{v} {t:.1f}" for v, t in med.items()), flush=True)
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sfs_jax.benchmarks.conv_grads",
                                description=__doc__.split("\n")[0])
    p.add_argument("--model", default="bisenet")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=192)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--dcrm", action="store_true", help="the network with DCRM (its generator)")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    shapes = network_convs(args.model, args.batch, args.height, args.width, args.dcrm)
    rows = time_shapes(shapes, args.rounds)
    totals = {v: round(sum(r["median_ms"][v] * r["count"] for r in rows), 1) for v in VARIANTS}
    print(json.dumps({"what": "conv grads per shape", "model": args.model, "batch": args.batch,
                      "height": args.height, "width": args.width, "dcrm": args.dcrm,
                      "rounds": args.rounds,
                      "totals_ms": totals, "shapes": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
