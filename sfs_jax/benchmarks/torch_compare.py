"""Our BiSeNet against the same BiSeNet V1 R18 in PyTorch, each framework in its own process.

``python -m sfs_jax.benchmarks.torch_compare [--alternations 4] [--rounds 5] [--quick]``

JAX's and PyTorch's thread pools fight for the cores when both live in one process (each slowed
the other by 15–50 % on a 2-core CPU), so every case is timed in fresh worker processes of one
framework each, alternated A B A B (the order flips every alternation); a worker times its
variants in rotating rounds and reports medians. The ratio ours / PyTorch is taken per
alternation; the result is the median ratio and its range.

Cases (vanilla BiSeNet R18, 11 classes; the PyTorch worker initialises the same random weights
with JAX, then times PyTorch alone):

- ``train_BxHxW``: one training step: forward in training mode (batch statistics), OHEM
  cross-entropy (threshold 0.7, at least valid/16 pixels) on the main logits and on both
  auxiliary heads, all upsampled bilinearly to the labels, backward, SGD with momentum 0.9 and
  weight decay 5e-4 on the conv kernels. Ours is ``step.train_step`` jitted with the state
  donated (what the trainer runs); PyTorch's is ``zero_grad / forward / backward / step`` with
  the reference implementation's ``OhemCELoss``.
- ``eval_1x640x1280``: the inference forward (logits upsampled to the input size). Ours takes the
  uint8 image (normalisation inside), PyTorch gets the normalised float tensor under
  ``torch.inference_mode()``. Ours is timed twice: the plain eval-mode model (``jax``, what
  evaluation runs) and with its BatchNorms folded into the convolutions once, before the
  compiled call (``jax_folded``, what a ``Predictor`` with ``fold_batch_norm`` runs; an export
  folds them into constants instead); the JSON's ``ratio_folded`` is the second against
  PyTorch's unfolded forward.
- ``dcrm_eval_1x640x1280`` / ``dcrm_train_8x128x192``: ours only, BiSeNet + DCRM (output
  placement) against vanilla in one worker; the ratio is DCRM's overhead.

The last printed line is one JSON object: per case the workers' medians in ms, the ratio per
alternation, its median and range. PyTorch is optional: without it the PyTorch cases are
refused with a message and exit status 2.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

CASES = {
    "train_4x64x96": ("train", 4, 64, 96),
    "train_8x128x192": ("train", 8, 128, 192),
    "train_2x320x320": ("train", 2, 320, 320),
    "eval_1x640x1280": ("eval", 1, 640, 1280),
    "dcrm_eval_1x640x1280": ("dcrm_eval", 1, 640, 1280),
    "dcrm_train_8x128x192": ("dcrm_train", 8, 128, 192),
}
QUICK_CASES = ("train_4x64x96", "dcrm_train_8x128x192")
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
        with torch.profiler.record_function("ohem"):  # benchmarks.step_profile groups by it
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
def compile_train_step(model: Any, state: Any, batch: dict, method: str = "auto") -> Any:
    """``step.train_step`` jitted with the state donated (the trainer's step), compiled with
    the convolution formulation ``method``; called as ``compiled(state, batch, key)``."""
    from sfs_jax import optim
    from sfs_jax import step as step_lib
    from sfs_jax.models import layers

    cfg = train_config()
    tx = optim.make_optimizer(cfg.train)
    fn = jax.jit(functools.partial(step_lib.train_step, model=model, tx=tx,
                                   train_config=cfg.train), donate_argnums=(0,))
    with layers.conv_method(method):
        return fn.lower(state, batch, jax.random.key(1)).compile()


def jax_train_step(model: Any, state: Any, batch: dict, method: str = "auto"
                   ) -> Callable[[], Any]:
    """A closure running one jitted, state-donating ``step.train_step`` (the trainer's step)."""
    holder = {"state": jax.tree_util.tree_map(jnp.copy, state)}
    key = jax.random.key(1)
    compiled = compile_train_step(model, holder["state"], batch, method)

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


def _case_inputs(kind: str, b: int, h: int, w: int, dcrm: bool = False) -> tuple:
    from sfs_jax import models, optim
    from sfs_jax import step as step_lib

    cfg = train_config()
    cfg.model.dcrm.enabled = dcrm
    model = models.create_from_config(cfg.model, NUM_CLASSES)
    state = step_lib.create_train_state(jax.random.key(0), model,
                                        optim.make_optimizer(cfg.train), (1, h, w, 3))
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (b, h, w, 3), dtype=np.uint8)
    labels = rng.integers(0, NUM_CLASSES, (b, h, w)).astype(np.int32)
    labels[:, : h // 8] = 255  # some ignored pixels, as real masks have
    return model, state, images, labels


def _jax_fns(kind: str, b: int, h: int, w: int, dcrm: bool, method: str
             ) -> Callable[[], Any]:
    model, state, images, labels = _case_inputs(kind, b, h, w, dcrm)
    if kind.endswith("train"):
        batch = {"image": jnp.asarray(images), "label": jnp.asarray(labels)}
        return jax_train_step(model, state, batch, method)
    apply = lambda v, x: model.apply(v, x, train=False)
    return jax_eval(apply, state.variables, jnp.asarray(images), method)


def _jax_folded_eval(b: int, h: int, w: int) -> Callable[[], Any]:
    """The inference path with BatchNorm folded once (``Predictor(fold_batch_norm=True)``)."""
    from sfs_jax.models import fold

    model, state, images, _ = _case_inputs("eval", b, h, w)
    x = jnp.asarray(images)
    pairs = fold.find_pairs(model, state.variables, x, train=False)
    folded = jax.jit(fold.fold_variables, static_argnums=1)(state.variables, pairs)
    apply = lambda v, x: fold.apply_folded(model, v, pairs, x, train=False)
    return jax_eval(apply, folded, x)


def worker_fns(framework: str, case: str, baseline: bool = False
               ) -> dict[str, Callable[[], Any]]:
    """The closures one worker process times for ``case`` (one framework only)."""
    kind, b, h, w = CASES[case]
    if framework == "jax":
        if kind.startswith("dcrm"):
            return {"vanilla": _jax_fns(kind, b, h, w, False, "auto"),
                    "dcrm": _jax_fns(kind, b, h, w, True, "auto")}
        fns = {"jax": _jax_fns(kind, b, h, w, False, "auto")}
        if kind == "eval":
            fns["jax_folded"] = _jax_folded_eval(b, h, w)
        if baseline:
            fns["jax_xla_conv"] = _jax_fns(kind, b, h, w, False, "xla")
            if kind == "train":
                fns["jax_matmul_grads"] = _jax_fns(kind, b, h, w, False, "matmul_grads")
        return fns
    torch = _import_torch()
    from sfs_jax.benchmarks import torch_bisenet
    from sfs_jax.models.layers import normalize_images

    _, state, images, labels = _case_inputs(kind, b, h, w)
    net = torch_bisenet.build_bisenet(NUM_CLASSES, output="native" if kind == "train" else "full")
    torch_bisenet.load_flax_variables(net, state.variables)
    t_images = torch.from_numpy(np.array(normalize_images(jnp.asarray(images)))
                                ).permute(0, 3, 1, 2).contiguous()
    if kind == "train":
        return {"torch": torch_train_step(torch, net, t_images,
                                          torch.from_numpy(labels.astype(np.int64)))}
    return {"torch": torch_eval(torch, net, t_images)}


def run_worker(framework: str, case: str, rounds: int, warmup: int, baseline: bool) -> dict:
    """Time one case in this process: ``{variant: median ms}`` plus every round's ms."""
    fns = worker_fns(framework, case, baseline)
    times = rotate_rounds(fns, rounds, warmup)
    return {"median_ms": {k: round(statistics.median(v), 2) for k, v in times.items()},
            "ms": {k: [round(t, 1) for t in v] for k, v in times.items()}}


def _spawn(framework: str, case: str, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, "-m", "sfs_jax.benchmarks.torch_compare", "--worker", framework,
           "--cases", case, "--rounds", str(args.rounds), "--warmup", str(args.warmup)]
    if args.baseline:
        cmd.append("--baseline")
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:]
        raise RuntimeError(f"{framework} worker for {case} failed: {' '.join(tail)}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def alternate(case: str, args: argparse.Namespace,
              spawn: Callable[[str, str, argparse.Namespace], dict] = _spawn) -> dict:
    """Alternate the case's workers A B, B A, …; the ratio per alternation, median and range."""
    kind = CASES[case][0]
    frameworks = ["jax"] if kind.startswith("dcrm") else ["jax", "torch"]
    per_alt = []
    for a in range(args.alternations):
        order = frameworks if a % 2 == 0 else frameworks[::-1]
        medians: dict[str, float] = {}
        for fw in order:
            medians.update(spawn(fw, case, args)["median_ms"])
        per_alt.append(medians)
    num, den = ("dcrm", "vanilla") if kind.startswith("dcrm") else ("jax", "torch")
    ratios = [m[num] / m[den] for m in per_alt]
    row = {"median_ms": {k: round(statistics.median(m[k] for m in per_alt), 1)
                         for k in per_alt[0]},
           "ms_per_alternation": per_alt, "ratios": [round(r, 3) for r in ratios],
           "ratio": round(statistics.median(ratios), 3),
           "ratio_range": [round(min(ratios), 3), round(max(ratios), 3)],
           "ratio_is": f"{num} / {den}"}
    for variant in ("jax_xla_conv", "jax_matmul_grads", "jax_folded"):
        if variant in per_alt[0]:
            row["ratio_" + variant.removeprefix("jax_")] = round(statistics.median(
                m[variant] / m["torch"] for m in per_alt), 3)
    return row


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m sfs_jax.benchmarks.torch_compare",
                                description=__doc__.split("\n")[0])
    p.add_argument("--cases", default=None,
                   help=f"comma-separated subset of {', '.join(CASES)} (default: all)")
    p.add_argument("--alternations", type=int, default=4,
                   help="worker pairs per case, the order flipping each time")
    p.add_argument("--rounds", type=int, default=5, help="timed rounds in each worker")
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--quick", action="store_true",
                   help=f"CI-sized: cases {', '.join(QUICK_CASES)}, 2 alternations of 2 rounds")
    p.add_argument("--baseline", action="store_true",
                   help="also time ours with XLA's convolution everywhere and, in training, "
                        "with the matmul backward everywhere ('matmul_grads')")
    p.add_argument("--worker", choices=("jax", "torch"), default=None, help=argparse.SUPPRESS)
    args = p.parse_args(list(argv))
    if args.quick:
        args.cases = args.cases or ",".join(QUICK_CASES)
        args.alternations, args.rounds = min(args.alternations, 2), min(args.rounds, 2)
    args.cases = [c.strip() for c in (args.cases or ",".join(CASES)).split(",") if c.strip()]
    unknown = [c for c in args.cases if c not in CASES]
    if unknown or not args.cases:
        p.error(f"unknown case(s) {unknown} (known: {', '.join(CASES)})")
    if args.rounds < 1 or args.warmup < 0 or args.alternations < 1:
        p.error("--rounds and --alternations must be >= 1 and --warmup >= 0")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    from sfs_jax.models import conv

    args = parse_args(sys.argv[1:] if argv is None else argv)
    if args.worker:
        print(json.dumps(run_worker(args.worker, args.cases[0], args.rounds, args.warmup,
                                    args.baseline)))
        return 0
    needs_torch = any(not CASES[c][0].startswith("dcrm") for c in args.cases)
    torch = _import_torch()
    if needs_torch and torch is None:
        print("error: PyTorch is not installed; the comparison needs it "
              "(pip install torch, the CPU wheel is enough)", file=sys.stderr)
        return 2
    result: dict[str, Any] = {
        "what": "BiSeNet R18 vs PyTorch BiSeNet V1 R18, same weights, separate processes "
                "alternated", "cpu": _cpu_name(), "cpus": os.cpu_count(),
        "avx512": "AVX512F" in conv.cpu_features(), "conv_method": conv.method_from_env(),
        "jax": jax.__version__,
        "torch": getattr(torch, "__version__", None), "alternations": args.alternations,
        "rounds": args.rounds, "date": time.strftime("%Y-%m-%d"),
        "load_average": os.getloadavg()[0], "cases": {}}
    for name in args.cases:
        row = alternate(name, args)
        result["cases"][name] = row
        print(f"{name}: " + ", ".join(f"{k} {v:.1f} ms" for k, v in row["median_ms"].items())
              + f"; {row['ratio_is']} = {row['ratio']:.3f} "
              f"({row['ratio_range'][0]:.3f}–{row['ratio_range'][1]:.3f})"
              + (f"; jax_folded / torch = {row['ratio_folded']:.3f}"
                 if "ratio_folded" in row else ""), flush=True)
    result["ratios"] = {k: v["ratio"] for k, v in result["cases"].items()}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
