"""Our BiSeNet against the same BiSeNet V1 R18 in PyTorch, in one process, rounds rotating.

``python -m sfs_jax.benchmarks.torch_compare [--rounds 10] [--cases train_4x64x96,...]``

Cases (vanilla BiSeNet R18, 11 classes, random weights shared by both frameworks):

- ``train_4x64x96`` / ``train_2x320x320``: one training step: forward in training mode (batch
  statistics), OHEM cross-entropy (threshold 0.7, at least valid/16 pixels) on the main logits and
  on both auxiliary heads, all upsampled bilinearly to the labels, backward, SGD with momentum 0.9
  and weight decay 5e-4 on the conv kernels. Ours is ``step.train_step`` jitted with the state
  donated (what the trainer runs); PyTorch's is ``zero_grad / forward / backward / step`` with the
  reference implementation's ``OhemCELoss``.
- ``eval_1x640x1280``: the inference forward (logits upsampled to the input size). Ours takes the
  uint8 image (normalisation inside), PyTorch gets the normalised float tensor; PyTorch runs under
  ``torch.inference_mode()``.

Each round times every variant once, in an order that rotates from round to round, so that load
from other processes falls on all of them alike; the figures are medians over rounds. With
``--baseline`` our model is also timed with XLA's convolution everywhere (``conv_method('xla')``,
what the package did before the shape-chosen convolution). The last printed line is one JSON
object: per case the medians in ms and ``ratio`` = ours / PyTorch (below 1: ours is faster).
PyTorch is optional: without it the module says so and exits with status 2.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

CASES = {
    "train_4x64x96": ("train", 4, 64, 96),
    "train_2x320x320": ("train", 2, 320, 320),
    "eval_1x640x1280": ("eval", 1, 640, 1280),
}
NUM_CLASSES = 11


def _import_torch() -> Any:
    try:
        import torch
    except ImportError:
        return None
    return torch


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def train_config() -> Any:
    from sfs_jax import config as config_lib

    cfg = config_lib.base_config()
    cfg.model.dcrm.enabled = False
    return cfg


# -------------------------------------------------------------------------------- PyTorch side
def torch_ohem(torch: Any, logits: Any, labels: Any, thresh: float = 0.7, min_kept_div: int = 16,
               ignore: int = 255) -> Any:
    """The BiSeNet reference implementation's ``OhemCELoss`` over the whole batch."""
    import torch.nn.functional as F

    n_min = int((labels != ignore).sum().item()) // min_kept_div
    loss = F.cross_entropy(logits, labels, ignore_index=ignore, reduction="none").view(-1)
    hard = loss[loss > -math.log(thresh)]
    if hard.numel() < n_min:
        hard, _ = loss.topk(n_min)
    return hard.mean()


def torch_train_step(torch: Any, net: Any, images: Any, labels: Any) -> Callable[[], Any]:
    """A closure running one PyTorch training step (same recipe as ours)."""
    import torch.nn.functional as F

    decay = [p for n, p in net.named_parameters() if n.endswith("weight") and p.ndim == 4]
    ids = {id(p) for p in decay}
    rest = [p for p in net.parameters() if id(p) not in ids]
    opt = torch.optim.SGD([{"params": decay, "weight_decay": 5e-4},
                           {"params": rest, "weight_decay": 0.0}], lr=0.01, momentum=0.9)
    size = tuple(labels.shape[1:])
    net.train()

    def step() -> Any:
        opt.zero_grad(set_to_none=True)
        logits, aux = net(images)
        up = [F.interpolate(t, size=size, mode="bilinear", align_corners=False)
              for t in (logits, *aux)]
        loss = sum(torch_ohem(torch, t, labels) for t in up)
        loss.backward()
        opt.step()
        return float(loss.item())

    return step


def torch_eval(torch: Any, net: Any, images: Any) -> Callable[[], Any]:
    net.eval()

    def forward() -> Any:
        with torch.inference_mode():
            return net(images)

    return forward


# ------------------------------------------------------------------------------------ our side
def jax_train_step(model: Any, state: Any, batch: dict, method: str = "auto"
                   ) -> Callable[[], Any]:
    """A closure running one jitted, state-donating ``step.train_step`` (the trainer's step)."""
    from sfs_jax import optim
    from sfs_jax import step as step_lib
    from sfs_jax.models import layers

    cfg = train_config()
    tx = optim.make_optimizer(cfg.train)
    fn = jax.jit(functools.partial(step_lib.train_step, model=model, tx=tx,
                                   train_config=cfg.train), donate_argnums=(0,))
    holder = {"state": jax.tree_util.tree_map(jnp.copy, state)}
    key = jax.random.key(1)
    with layers.conv_method(method):
        compiled = fn.lower(holder["state"], batch, key).compile()

    def step() -> Any:
        holder["state"], metrics = compiled(holder["state"], batch, key)
        jax.block_until_ready(holder["state"])
        return float(metrics["loss"])

    return step


def jax_eval(apply: Callable[..., Any], variables: Any, images: jax.Array, method: str = "auto"
             ) -> Callable[[], Any]:
    from sfs_jax.models import layers

    with layers.conv_method(method):
        compiled = jax.jit(apply).lower(variables, images).compile()
    return lambda: jax.block_until_ready(compiled(variables, images))


# ---------------------------------------------------------------------------------- the rounds
def rotate_rounds(fns: dict[str, Callable[[], Any]], rounds: int, warmup: int = 1
                  ) -> dict[str, list[float]]:
    """Milliseconds of each ``fns`` entry per round; the starting entry rotates every round."""
    names = list(fns)
    for _ in range(warmup):
        for name in names:
            fns[name]()
    times: dict[str, list[float]] = {n: [] for n in names}
    for r in range(rounds):
        k = r % len(names)
        for name in names[k:] + names[:k]:
            start = time.perf_counter()
            fns[name]()
            times[name].append(1e3 * (time.perf_counter() - start))
    return times


def build_case(torch: Any, kind: str, b: int, h: int, w: int, *, baseline: bool
               ) -> dict[str, Callable[[], Any]]:
    from sfs_jax import models, optim
    from sfs_jax import step as step_lib
    from sfs_jax.benchmarks import torch_bisenet
    from sfs_jax.models.layers import normalize_images

    cfg = train_config()
    model = models.create_from_config(cfg.model, NUM_CLASSES)

    state = step_lib.create_train_state(jax.random.key(0), model,
                                        optim.make_optimizer(cfg.train), (1, h, w, 3))
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (b, h, w, 3), dtype=np.uint8)
    labels = rng.integers(0, NUM_CLASSES, (b, h, w)).astype(np.int32)
    labels[:, : h // 8] = 255  # some ignored pixels, as real masks have
    net = torch_bisenet.build_bisenet(NUM_CLASSES, output="native" if kind == "train" else "full")
    torch_bisenet.load_flax_variables(net, state.variables)
    t_images = torch.from_numpy(np.array(normalize_images(jnp.asarray(images)))
                                ).permute(0, 3, 1, 2).contiguous()
    fns: dict[str, Callable[[], Any]] = {}
    if kind == "train":
        batch = {"image": jnp.asarray(images), "label": jnp.asarray(labels)}
        fns["jax"] = jax_train_step(model, state, batch)
        if baseline:
            fns["jax_xla_conv"] = jax_train_step(model, state, batch, "xla")
        fns["torch"] = torch_train_step(torch, net, t_images,
                                        torch.from_numpy(labels.astype(np.int64)))
    else:
        x = jnp.asarray(images)
        apply = lambda v, x: model.apply(v, x, train=False)
        fns["jax"] = jax_eval(apply, state.variables, x)
        if baseline:
            fns["jax_xla_conv"] = jax_eval(apply, state.variables, x, "xla")
        fns["torch"] = torch_eval(torch, net, t_images)
    return fns


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m sfs_jax.benchmarks.torch_compare",
                                description=__doc__.split("\n")[0])
    p.add_argument("--cases", default=",".join(CASES),
                   help=f"comma-separated subset of {', '.join(CASES)}")
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--baseline", action="store_true",
                   help="also time ours with XLA's convolution everywhere (before the fix)")
    args = p.parse_args(list(argv))
    args.cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in args.cases if c not in CASES]
    if unknown or not args.cases:
        p.error(f"unknown case(s) {unknown} (known: {', '.join(CASES)})")
    if args.rounds < 1 or args.warmup < 0:
        p.error("--rounds must be >= 1 and --warmup >= 0")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    torch = _import_torch()
    if torch is None:
        print("error: PyTorch is not installed; the comparison needs it "
              "(pip install torch, the CPU wheel is enough)", file=sys.stderr)
        return 2
    result: dict[str, Any] = {
        "what": "BiSeNet R18 vs PyTorch BiSeNet V1 R18, same weights, rotating rounds",
        "cpu": _cpu_name(), "cpus": os.cpu_count(), "jax": jax.__version__,
        "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
        "rounds": args.rounds, "cases": {},
    }
    for name in args.cases:
        kind, b, h, w = CASES[name]
        fns = build_case(torch, kind, b, h, w, baseline=args.baseline)
        times = rotate_rounds(fns, args.rounds, args.warmup)
        med = {k: statistics.median(v) for k, v in times.items()}
        row = {"median_ms": {k: round(v, 2) for k, v in med.items()},
               "ratio": round(med["jax"] / med["torch"], 3)}
        for k in med:
            if k not in ("jax", "torch"):
                row[f"ratio_{k}"] = round(med[k] / med["torch"], 3)
        result["cases"][name] = row
        print(f"{name}: " + ", ".join(f"{k} {v:.1f} ms" for k, v in med.items())
              + f"; ours / torch = {row['ratio']:.3f}", flush=True)
    result["ratios"] = {k: v["ratio"] for k, v in result["cases"].items()}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
