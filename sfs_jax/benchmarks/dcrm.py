"""Where DCRM's time goes: ``python -m sfs_jax.benchmarks.dcrm [--height 640 --width 1280]``.

At the paper's placement DCRM runs on full-resolution scores, and its cost there decides whether
the ≤ 3 % overhead target is reachable at all. This times each part of the module on random
scores (the generator's 3×3 conv, PUDF's pool + upsample, the 1×1 conv to C² channels and the
per-pixel mat-vec, the pooled-grid product the module uses instead, the whole module) and two
other ways of applying the filter without materialising the C² tensor ``W`` (the pooled-grid
product with nearest upsampling; an outer product), so the conclusion in
``docs/BENCHMARKS.md`` can be re-checked on any machine. ``--train-tiles auto 0 2 …`` also
times the module's training step (forward and backward, batch statistics) at each band height
of :mod:`sfs_jax.models.dcrm_tiled` (``auto``: the size rule's choice, ``0``: untiled), in
rotating rounds, since which one wins in training depends on the machine and the size.
``--train-parts`` times, in rotating rounds, the forward + backward of each part of the untiled
module in training mode at ``--batch`` (the whole module; the generator's ConvBNReLU; its
convolution alone; the filter on the pooled grid; PUDF's pool): where DCRM's training overhead
goes (``docs/BENCHMARKS.md``, "DCRM's overhead"). ``--profile`` instead traces the whole module
in eval, as evaluation runs it, ``--runs`` calls after ``--warmup``, and lists its XLA operations
by their mean time per call (needs ``xprof``, and the module run as a program: the trace flag is
set before JAX starts): which of them run at matmul speed and which are memory-bound. Prints a
table, then one JSON object (milliseconds; the parts' figures are medians of ``--runs``).
"""

from __future__ import annotations

import os
import sys

if __name__ == "__main__" and "--profile" in sys.argv[1:]:  # before XLA starts, or no names
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_cpu_enable_xprof_traceme=true").strip()

import argparse  # noqa: E402
import collections  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402
from typing import Any  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from sfs_jax.benchmarks.step_profile import (  # noqa: E402
    _SCOPE,
    parse_hlo,
    trace_thunks,
    xprof_reader,
)
from sfs_jax.models import dcrm, dcrm_factored, dcrm_tiled  # noqa: E402
from sfs_jax.timing import time_fn, time_interleaved  # noqa: E402


def _conv3x3(z: jax.Array, kernel: jax.Array) -> jax.Array:
    return jax.lax.conv_general_dilated(z, kernel, (1, 1), "SAME",
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


def outer_product(h: jax.Array, p: jax.Array, kernel: jax.Array) -> jax.Array:
    """``T = (h ⊗ P) · A'``: one matmul over K·C channels instead of forming ``W``."""
    k, c = h.shape[-1], p.shape[-1]
    u = (h[..., :, None] * p[..., None, :]).reshape(*h.shape[:-1], k * c)
    a = kernel.reshape(k, c, c).transpose(0, 2, 1).reshape(k * c, c)
    return jnp.einsum("...n,nc->...c", u, a)


def parts(height: int, width: int, num_classes: int, hidden: int, pool: int
          ) -> dict[str, tuple[Callable[..., Any], tuple]]:
    """Name → (jitted function, arguments) for every timed part."""
    c, k = num_classes, hidden
    keys = jax.random.split(jax.random.key(0), 5)
    z = jax.random.normal(keys[0], (1, height, width, c))
    h = jax.random.normal(keys[1], (1, height, width, k))
    kernel = 0.01 * jax.random.normal(keys[2], (k, c * c))
    conv = 0.1 * jax.random.normal(keys[3], (3, 3, c, k))
    p = dcrm.pudf_pool(z, pool)
    module = dcrm.DCRM(c, hidden=(k,), pool=pool)
    variables = module.init(keys[4], z)
    # Non-zero last layer: at init the filter is zero and XLA could fold the work away.
    variables = jax.tree_util.tree_map(lambda x: x + 0.01, variables)
    pooled = jax.lax.reduce_window(z, -jnp.inf, jax.lax.max, (1, pool, pool, 1),
                                   (1, pool, pool, 1), "VALID")
    out = {
        "max-pool only": (lambda z: jax.lax.reduce_window(
            z, -jnp.inf, jax.lax.max, (1, pool, pool, 1), (1, pool, pool, 1), "VALID"), (z,)),
        "PUDF pool + bilinear upsample": (lambda z: dcrm.pudf_pool(z, pool), (z,)),
        "PUDF pool + nearest upsample": (lambda z: dcrm.pudf_pool(z, pool, "nearest"), (z,)),
        f"generator 3x3 conv {c}->{k}": (_conv3x3, (z, conv)),
        f"1x1 conv {k}->{c * c}, W materialised": (
            lambda h, a: jnp.einsum("...k,kn->...n", h, a), (h, kernel)),
        "1x1 conv + mat-vec, W formed (converters' way)": (
            lambda h, p, a: dcrm.dynamic_filter(jnp.einsum("...k,kn->...n", h, a), p),
            (h, p, kernel)),
        "pooled-grid product, no W (DCRM's way)": (
            lambda h, q, a, bias: dcrm_factored.factored_filter(h, a, bias, q, "bilinear"),
            (h, dcrm_tiled.pool_grid(z, pool), kernel, jnp.zeros((c * c,)))),
        "whole DCRM module (eval)": (lambda v, z: module.apply(v, z), (variables, z)),
        "alternative: outer product h x P, matmul": (outer_product, (h, p, kernel)),
    }
    if height % pool == 0 and width % pool == 0:  # nearest: each pixel reads one pooled cell
        out["pooled-grid product, nearest upsampling"] = (
            lambda h, q, a, bias: dcrm_factored.factored_filter(h, a, bias, q, "nearest"),
            (h, pooled, kernel, jnp.zeros((c * c,))))
    return {name: (jax.jit(fn), args) for name, (fn, args) in out.items()}


def op_label(info: dict[str, Any]) -> str:
    """A short name for one HLO instruction: the most telling of its operations' scopes (an
    einsum's subscripts, a convolution's name scope, the pool), without the module's
    ``jit(…)/DCRM/while/body/…/checkpoint/`` prefix; the opcode and shape where XLA kept none."""
    names = info["op_names"]
    if not names:
        return f"{info['opcode']} {info['shape']}"
    named = [n for n in names if "->" in n or _SCOPE.search(n) or "pool" in n] or names
    scopes = [q for q in named[0].split("/") if q and not q.startswith("jit(")
              and q not in ("DCRM", "while", "body", "closed_call", "checkpoint")]
    return "/".join(scopes[-2:]) or info["opcode"]


def aggregate_ops(hlo: dict[str, dict[str, Any]], events: Sequence[tuple[str, float]],
                  calls: int, top: int = 12) -> list[dict[str, Any]]:
    """Trace events (``(name, µs)`` over ``calls`` calls) → the HLO instructions by mean time per
    call, ``{"instruction", "op", "ms", "count"}`` (count: executions per call), the ``top``
    largest first and the rest as one ``(other)`` row; loops and calls are left out (their
    bodies' operations are counted)."""
    ms: dict[str, float] = collections.defaultdict(float)
    count: dict[str, int] = collections.defaultdict(int)
    for name, us in events:
        if name in hlo and hlo[name]["opcode"] not in ("while", "call", "conditional"):
            ms[name] += us / 1e3 / calls
            count[name] += 1
    order = sorted(ms, key=ms.get, reverse=True)
    ops = [{"instruction": n, "op": op_label(hlo[n]), "ms": ms[n], "count": count[n] // calls}
           for n in order[:top]]
    if order[top:]:
        ops.append({"instruction": "(other)", "op": f"{len(order) - top} more",
                    "ms": sum(ms[n] for n in order[top:]), "count": 0})
    return ops


def profile_eval(height: int, width: int, num_classes: int, hidden: int, pool: int,
                 calls: int, warmup: int = 1, top: int = 12) -> dict[str, Any]:
    """The eval module at batch 1, traced over ``calls`` calls after ``warmup``:
    ``{"wall_ms", "ops"}`` (:func:`aggregate_ops`). Raises if the trace names no operation
    (XLA was started without ``--xla_cpu_enable_xprof_traceme``: run the module as a program)."""
    c = num_classes
    z = jax.random.normal(jax.random.key(0), (1, height, width, c))
    module = dcrm.DCRM(c, hidden=(hidden,), pool=pool)
    variables = jax.tree_util.tree_map(lambda x: x + 0.01, module.init(jax.random.key(1), z))
    compiled = jax.jit(lambda v, z: module.apply(v, z)).lower(variables, z).compile()
    hlo = parse_hlo(compiled.as_text())
    events, wall = trace_thunks(lambda: compiled(variables, z), calls, warmup)
    ops = aggregate_ops(hlo, events, calls, top)
    if not ops:
        raise RuntimeError("the trace names no XLA operation: run `python -m "
                           "sfs_jax.benchmarks.dcrm --profile` (XLA_FLAGS must hold "
                           "--xla_cpu_enable_xprof_traceme=true before JAX starts)")
    return {"wall_ms": 1e3 * wall, "ops": ops}


def tile_label(tile: int | None, shape: Sequence[int], train: bool = True) -> str:
    """``tile=…`` with what it means at ``shape`` (B, H, W, C), in training by default: rows per
    band, or untiled."""
    name = f"tile={'auto' if tile is None else tile}"
    if not dcrm_tiled.use_tiles(shape, tile, train=train):
        return f"{name} (untiled)"
    rows = dcrm_tiled.choose_tile(*shape) if tile is None else min(tile, shape[1])
    return f"{name} ({rows} rows per band)"


def train_steps(batch: int, height: int, width: int, num_classes: int, hidden: int, pool: int,
                tiles: Sequence[int | None]) -> dict[str, tuple[Callable[..., Any], tuple]]:
    """Label → (jitted gradient of a linear loss of DCRM in training mode, arguments) per tile."""
    c = num_classes
    keys = jax.random.split(jax.random.key(1), 3)
    z = jax.random.normal(keys[0], (batch, height, width, c))
    target = jax.random.normal(keys[1], z.shape)
    out = {}
    for tile in tiles:
        module = dcrm.DCRM(c, hidden=(hidden,), pool=pool, tile=tile)
        variables = jax.tree_util.tree_map(lambda x: x + 0.01, module.init(keys[2], z))

        def loss(params, z, module=module, stats=variables["batch_stats"]):
            refined, _ = module.apply({"params": params, "batch_stats": stats}, z, train=True,
                                      mutable=["batch_stats"])
            return jnp.vdot(refined, target)

        out[f"DCRM train step, {tile_label(tile, z.shape)}"] = (
            jax.jit(jax.grad(loss, argnums=(0, 1))), (variables["params"], z))
    return out


def train_parts(batch: int, height: int, width: int, num_classes: int, hidden: int, pool: int
                ) -> dict[str, tuple[Callable[..., Any], tuple]]:
    """Label → (jitted gradient of a linear loss of one part of the untiled module in training
    mode, arguments): the parts' forward + backward, each on its own random input."""
    from sfs_jax.models.layers import ConvBNReLU, conv2d
    from sfs_jax.models.pool import max_pool_grid

    c, k = num_classes, hidden
    keys = jax.random.split(jax.random.key(2), 8)
    z = jax.random.normal(keys[0], (batch, height, width, c))
    dz = jax.random.normal(keys[1], z.shape)
    dh = jax.random.normal(keys[2], (batch, height, width, k))
    module = dcrm.DCRM(c, hidden=(hidden,), pool=pool, tile=0)
    variables = jax.tree_util.tree_map(lambda x: x + 0.01, module.init(keys[3], z))

    def whole(params, z):
        out, _ = module.apply({"params": params, "batch_stats": variables["batch_stats"]}, z,
                              train=True, mutable=["batch_stats"])
        return jnp.vdot(out, dz)

    gen = ConvBNReLU(k, 3)
    gen_vars = gen.init(keys[4], z, True)

    def generator(params, z):
        out, _ = gen.apply({"params": params, "batch_stats": gen_vars["batch_stats"]}, z, True,
                           mutable=["batch_stats"])
        return jnp.vdot(out, dh)

    kernel = jax.random.normal(keys[5], (3, 3, c, k)) * 0.1

    def conv(kernel, z):
        return jnp.vdot(conv2d(z, kernel, (1, 1), ((1, 1), (1, 1))), dh)

    h = jax.nn.relu(dh)
    pooled = max_pool_grid(z, pool)
    head = (jax.random.normal(keys[6], (k, c * c)) * 0.1,
            jax.random.normal(keys[7], (c * c,)) * 0.1)

    def filter_(h, kernel, bias, pooled):
        return jnp.vdot(dcrm_factored.factored_filter(h, kernel, bias, pooled, "bilinear"), dz)

    def pool_(z):
        return jnp.vdot(max_pool_grid(z, pool), pooled)

    grad = lambda f, n: jax.jit(jax.grad(f, argnums=tuple(range(n))))  # noqa: E731
    return {"train part: whole module": (grad(whole, 2), (variables["params"], z)),
            "train part: generator ConvBNReLU": (grad(generator, 2), (gen_vars["params"], z)),
            "train part: generator conv alone": (grad(conv, 2), (kernel, z)),
            "train part: filter on the pooled grid": (grad(filter_, 4), (h, *head, pooled)),
            "train part: PUDF max-pool": (grad(pool_, 1), (z,))}


def _tile(text: str) -> int | None:
    if text == "auto":
        return None
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"a tile is 'auto' or rows >= 0, got '{text}'")
    return int(text)


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m sfs_jax.benchmarks.dcrm", allow_abbrev=False,
                                description=__doc__.split("\n")[0])
    p.add_argument("--height", type=int, default=640)
    p.add_argument("--width", type=int, default=1280)
    p.add_argument("--num-classes", type=int, default=11)
    p.add_argument("--hidden", type=int, default=32, help="generator width")
    p.add_argument("--pool", type=int, default=20)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--batch", type=int, default=1, help="images per call of the training step")
    p.add_argument("--train-tiles", nargs="*", type=_tile, default=[],
                   help="time the training step at these tiles ('auto', 0 = untiled, rows)")
    p.add_argument("--profile", action="store_true",
                   help="trace the whole module in eval and list its operations by time "
                        "(needs xprof), instead of timing the parts")
    p.add_argument("--train-parts", action="store_true",
                   help="time each part's forward + backward in training mode at --batch")
    args = p.parse_args(list(argv))
    if min(args.height, args.width, args.num_classes, args.hidden, args.pool, args.runs,
           args.batch) < 1:
        p.error("sizes, --batch, --pool and --runs must be >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    result: dict[str, Any] = {"height": args.height, "width": args.width,
                              "num_classes": args.num_classes, "hidden": args.hidden,
                              "pool": args.pool, "runs": args.runs,
                              "device": jax.devices()[0].platform, "ms": {}}
    if args.profile:
        xprof_reader()
        result.update(profile_eval(args.height, args.width, args.num_classes, args.hidden,
                                   args.pool, args.runs, args.warmup))
        print(f"whole DCRM module (eval), traced: {result['wall_ms']:.1f} ms a call; "
              "mean time per call of its operations (a few run side by side):")
        for op in result["ops"]:
            calls = f"×{op['count']}" if op["count"] else ""
            print(f"  {op['ms']:8.1f} ms {calls:>5s}  {op['instruction']:28s} {op['op']}")
        print(json.dumps(result))
        return 0
    for name, (fn, fn_args) in parts(args.height, args.width, args.num_classes, args.hidden,
                                     args.pool).items():
        ms = 1e3 * time_fn(fn, *fn_args, warmup=args.warmup, runs=args.runs)["median"]
        result["ms"][name] = ms
        print(f"{name:45s} {ms:9.1f} ms", flush=True)
    sizes = (args.batch, args.height, args.width, args.num_classes, args.hidden, args.pool)
    training = {}
    if args.train_tiles:
        training.update(train_steps(*sizes, args.train_tiles))
    if args.train_parts:
        training.update(train_parts(*sizes))
    if training:  # one set of rotating rounds over every training candidate asked for
        result["train_batch"] = args.batch
        for name, seconds in time_interleaved(training, args.runs, args.warmup).items():
            ms = 1e3 * statistics.median(seconds)
            result["ms"][name] = ms
            print(f"{name:45s} {ms:9.1f} ms (batch {args.batch})", flush=True)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
