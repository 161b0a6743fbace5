"""Where one training step's time goes, ours and PyTorch's, grouped the same way.

``python -m sfs_jax.benchmarks.step_profile [--case train_8x128x192] [--steps 3]
[--conv-method auto] [--json OUT]``

The step is ``benchmarks.torch_compare``'s (BiSeNet R18, OHEM on the main and both auxiliary
heads, SGD with momentum), each framework profiled in its own worker process (their thread pools
slow each other in one process). Ours: ``jax.profiler`` with XLA's per-thunk trace events
(``--xla_cpu_enable_xprof_traceme``), each thunk named after its HLO instruction and grouped by
the name scopes the library puts on its operations (``conv…/conv_dW``, ``conv_dx``, ``max_pool``,
``resize``, ``loss``, ``optimizer``, the BatchNorm modules); a fusion counts for the first group
it touches in that order (the heads' upsampling fused into the loss counts as resize, as
PyTorch's ``upsample_bilinear2d`` does). PyTorch's: ``torch.profiler`` self CPU time per
operator, each operator counted for its nearest categorised ancestor
(``aten::convolution_backward`` holds both gradients there, so the two conv-backward rows are
compared as one).

The two sides count differently: XLA runs independent thunks concurrently on its two worker
threads (the sum of thunk times is thread-time), PyTorch runs one operator at a time with
intra-op threads inside it (the sum is wall time). So each column is put in one unit: a group's
share of that side's summed operation time × the side's measured step time while profiled.

Groups: conv forward, conv backward (dx, dW), BatchNorm, resize, max pool, loss (OHEM, forward
and backward), optimiser, transposes/copies, the rest (ReLU, adds, attention, …); and the
convolutions by shape (kernel, channels in → out, input size). The last line is JSON.
"""

from __future__ import annotations

import os

if "--worker" in os.sys.argv:  # the trace flag must be set before XLA starts
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + " --xla_cpu_enable_xprof_traceme=true").strip()

import argparse  # noqa: E402
import collections  # noqa: E402
import glob  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

GROUPS = ("conv forward", "conv backward dx", "conv backward dW", "BatchNorm", "resize",
          "max pool", "loss (OHEM)", "optimiser", "transposes/copies", "rest")
_SCOPE = re.compile(r"conv(\d+)x(\d+)s(\d+)_(\d+)-(\d+)_at(\d+)x(\d+)")
_BN = re.compile(r"/(?:bn\d*|\w*_bn|BatchNorm_\d+)/")


# ------------------------------------------------------------------------------- HLO parsing
def parse_hlo(text: str) -> dict[str, dict[str, Any]]:
    """Every instruction of an HLO module's text: ``{name: {name, opcode, shape, op_names,
    calls}}``, a fusion's ``op_names`` including those of its fused computation."""
    instructions: dict[str, dict[str, Any]] = {}
    computations: dict[str, list[str]] = collections.defaultdict(list)
    current = None
    for line in text.splitlines():
        head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) \(.*\{\s*$", line)
        if head:
            current = head.group(1)
            continue
        m = re.match(r"^\s*(?:ROOT )?%?([\w.\-]+) = (.*)$", line)
        if not m or current is None:
            continue
        name, rest = m.groups()
        shape, _, after = _split_shape(rest)
        op = re.match(r"([a-z][\w\-]*)\(", after)
        calls = re.findall(r"calls=%?([\w.\-]+)", after)
        names = re.findall(r'op_name="([^"]*)"', after)
        instructions[name] = {"name": name, "opcode": op.group(1) if op else "?", "shape": shape,
                              "op_names": names, "calls": calls}
        computations[current].append(name)
    for info in instructions.values():
        for called in info["calls"]:
            for inner in computations.get(called, []):
                info["op_names"] = info["op_names"] + instructions[inner]["op_names"]
                if instructions[inner]["opcode"] in ("convolution", "dot"):
                    info.setdefault("inner_ops", []).append(instructions[inner])
    return instructions


def _split_shape(rest: str) -> tuple[str, str, str]:
    if rest.startswith("("):
        depth = 0
        for i, ch in enumerate(rest):
            depth += ch == "("
            depth -= ch == ")"
            if depth == 0:
                return rest[: i + 1], " ", rest[i + 1:].lstrip()
    shape, _, after = rest.partition(" ")
    return shape, " ", after


def _dims(shape: str) -> tuple[int, ...]:
    m = re.search(r"\[([\d,]*)\]", shape)
    return tuple(int(d) for d in m.group(1).split(",") if d) if m else ()


def conv_key(kh: int, kw: int, ci: int, co: int, h: int, w: int) -> str:
    """One convolution shape, the same text on both sides: ``3x3 64→128 @32x48``."""
    return f"{kh}x{kw} {ci}→{co} @{h}x{w}"


def conv_kernels(hlo: dict[str, dict[str, Any]]) -> dict[tuple[int, ...], str]:
    """Every scoped convolution's kernel dimensions (sorted) → its shape key: XLA's rewrites of
    a convolution's gradient often drop the metadata, and the kernel's shape still names it."""
    kernels: dict[tuple[int, ...], str] = {}
    for info in hlo.values():
        for name in info["op_names"]:
            m = _SCOPE.search(name)
            if m:
                kh, kw, _, ci, co, h, w = (int(g) for g in m.groups())
                kernels.setdefault(tuple(sorted((kh, kw, ci, co))), conv_key(kh, kw, ci, co, h, w))
    return kernels


def classify_jax(info: dict[str, Any], kernels: dict[tuple[int, ...], str] | None = None
                 ) -> tuple[str, str | None]:
    """(group, conv shape key or None) of one HLO instruction, from its name scopes; a
    convolution without any (a rewritten gradient, alone or in a fusion) is a dW when its output
    has a kernel's dimensions (``conv_kernels``), else a dx."""
    names = info["op_names"]
    for name in names:
        m = _SCOPE.search(name)
        if not m:
            continue
        kh, kw, _, ci, co, h, w = (int(g) for g in m.groups())
        key = conv_key(kh, kw, ci, co, h, w)
        if "/conv_dW" in name:
            return "conv backward dW", key
        if "/conv_dx" in name:
            return "conv backward dx", key
        if "transpose(" in name.split(m.group(0))[0]:  # XLA's own conv, differentiated
            ops = [info, *info.get("inner_ops", [])]
            if any(_dims(o["shape"]) == (kh, kw, ci, co) for o in ops):
                return "conv backward dW", key
            return "conv backward dx", key
        return "conv forward", key
    convs = [o for o in (info, *info.get("inner_ops", ())) if o["opcode"] == "convolution"]
    if convs and not any(_SCOPE.search(n) for n in names):  # also inside a (YNNPACK) fusion
        key = (kernels or {}).get(tuple(sorted(_dims(convs[0]["shape"]))))
        return ("conv backward dW", key) if key else ("conv backward dx", None)
    for group, scope in (("max pool", "max_pool"), ("resize", "resize"),
                         ("loss (OHEM)", "loss"), ("optimiser", "optimizer")):
        marker = re.compile(rf"[/(]{scope}[/)]")  # 'loss' is 'jvp(loss)' under autodiff
        if any(marker.search(n + "/") for n in names):
            return group, None
    if any(_BN.search(n + "/") for n in names):
        return "BatchNorm", None
    if info["opcode"] in ("transpose", "copy") or "transpose_copy" in info["name"]:
        return "transposes/copies", None
    return "rest", None


# ---------------------------------------------------------------------------------- workers
def _tally(items: Any, steps: int, extra: dict[str, Any]) -> dict[str, Any]:
    """One worker's result from ``(µs, group, conv shape key or None)`` over ``steps`` steps."""
    groups: dict[str, float] = collections.defaultdict(float)
    shapes: dict[str, dict[str, float]] = collections.defaultdict(
        lambda: collections.defaultdict(float))
    for us, group, key in items:
        ms = us / 1e3 / steps
        groups[group] += ms
        if key is not None:
            shapes[key]["forward" if group == "conv forward" else "backward"] += ms
    return {**extra, "groups": dict(groups),
            "conv_shapes": {k: dict(v) for k, v in shapes.items()}}


def _jax_worker(case: str, steps: int, method: str) -> dict[str, Any]:
    import jax
    import jax.numpy as jnp

    from sfs_jax.benchmarks import torch_compare as tc

    xprof_reader()

    _, b, h, w = tc.CASES[case]
    model, state, images, labels = tc._case_inputs("train", b, h, w)
    batch = {"image": jnp.asarray(images), "label": jnp.asarray(labels)}
    key = jax.random.key(1)
    compiled = tc.compile_train_step(model, state, batch, method)
    hlo = parse_hlo(compiled.as_text())
    kernels = conv_kernels(hlo)
    holder = [state]

    def step() -> Any:
        holder[0], _ = compiled(holder[0], batch, key)
        return holder[0]

    events, wall = trace_thunks(step, steps)
    thunks = ((us, *classify_jax(hlo[name], kernels)) for name, us in events if name in hlo)
    return _tally(thunks, steps, {"framework": "jax", "conv_method": method,
                                  "step_wall_ms": 1e3 * wall})


def xprof_reader() -> Any:
    """xprof's trace converter, or exit with how to install it (checked before any work)."""
    try:
        from xprof.convert import raw_to_tool_data
    except ImportError:
        sys.exit("reading JAX's trace needs xprof (pip install 'sfs_jax[profile]')")
    return raw_to_tool_data


def trace_thunks(call: Callable[[], Any], calls: int, warmup: int = 2
                 ) -> tuple[list[tuple[str, float]], float]:
    """``call()`` (returning arrays) ``warmup`` times, then ``calls`` times under
    ``jax.profiler``: every trace event as ``(name, µs)`` (XLA's thunks are named after their HLO
    instructions when ``--xla_cpu_enable_xprof_traceme`` was set before XLA started) and the
    wall seconds per call while traced."""
    import jax
    raw_to_tool_data = xprof_reader()
    for _ in range(warmup):
        jax.block_until_ready(call())
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        with jax.profiler.trace(tmp):
            for _ in range(calls):
                jax.block_until_ready(call())
        wall = (time.perf_counter() - start) / calls
        path = glob.glob(f"{tmp}/**/*.xplane.pb", recursive=True)[0]
        data, _ = raw_to_tool_data.xspace_to_tool_data([path], "trace_viewer@", {})
    events = json.loads(data)
    events = events["traceEvents"] if isinstance(events, dict) else events
    return [(e["name"], float(e.get("dur", 0.0))) for e in events
            if e.get("ph") == "X" and "name" in e], wall


_TORCH_GROUPS = (
    ("ConvolutionBackward", "conv backward"), ("aten::convolution_backward", "conv backward"),
    ("aten::convolution", "conv forward"), ("aten::_convolution", "conv forward"),
    ("NativeBatchNormBackward", "BatchNorm"), ("aten::native_batch_norm_backward", "BatchNorm"),
    ("aten::batch_norm", "BatchNorm"), ("UpsampleBilinear2DBackward", "resize"),
    ("aten::upsample_bilinear2d", "resize"), ("MaxPool2DWithIndicesBackward", "max pool"),
    ("aten::max_pool2d", "max pool"), ("Optimizer.step", "optimiser"),
    ("Optimizer.zero_grad", "optimiser"), ("ohem", "loss (OHEM)"),
    ("NllLossBackward", "loss (OHEM)"), ("LogSoftmaxBackward", "loss (OHEM)"),
    ("TopkBackward", "loss (OHEM)"), ("IndexBackward", "loss (OHEM)"),
    ("MeanBackward", "loss (OHEM)"), ("ViewBackward", "loss (OHEM)"),
    ("aten::copy_", "transposes/copies"), ("aten::clone", "transposes/copies"),
    ("aten::contiguous", "transposes/copies"),
)


def _torch_group(event: Any) -> str:
    node = event
    while node is not None:
        for marker, group in _TORCH_GROUPS:
            if marker in node.name:
                return group
        node = node.cpu_parent
    return "rest"


def _torch_conv_key(event: Any) -> str | None:
    node = event
    while node is not None and node.name not in ("aten::convolution",
                                                  "aten::convolution_backward"):
        node = node.cpu_parent
    if node is None or not node.input_shapes:
        return None
    shapes = node.input_shapes
    x, wt = (shapes[0], shapes[1]) if node.name == "aten::convolution" else (shapes[1], shapes[2])
    if len(x) != 4 or len(wt) != 4:
        return None
    return conv_key(wt[2], wt[3], wt[1], wt[0], x[2], x[3])


def _torch_worker(case: str, steps: int) -> dict[str, Any]:
    import torch
    from torch.profiler import ProfilerActivity, profile

    from sfs_jax.benchmarks import torch_compare as tc

    step = tc.worker_fns("torch", case)["torch"]  # the loss runs under record_function("ohem")
    for _ in range(2):
        step()
    start = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for _ in range(steps):
            step()
    wall = (time.perf_counter() - start) / steps

    def operators() -> Any:
        for event in prof.events():
            if event.self_cpu_time_total > 0:
                group = _torch_group(event)
                key = _torch_conv_key(event) if group.startswith("conv") else None
                yield event.self_cpu_time_total, group, key

    return _tally(operators(), steps, {"framework": "torch", "step_wall_ms": 1e3 * wall,
                                       "threads": torch.get_num_threads()})


# ------------------------------------------------------------------------------------ report
def apportion(result: dict[str, Any]) -> dict[str, float]:
    """Each group's share of the summed operation time × the step's wall time (ms)."""
    total = sum(result["groups"].values()) or 1.0
    return {g: v / total * result["step_wall_ms"] for g, v in result["groups"].items()}


def table(results: list[dict[str, Any]]) -> str:
    """Markdown: one column per profiled worker, ms of the step per group (``apportion``)."""
    heads = [r["framework"] + (f" ({r['conv_method']})" if "conv_method" in r else "")
             for r in results]
    lines = ["| group (ms per step) | " + " | ".join(heads) + " |",
             "|---|" + "---:|" * len(results)]
    for group in GROUPS:
        cells = []
        for r in results:
            g = apportion(r)
            if r["framework"] == "torch" and group == "conv backward dx":
                cells.append(f"{g.get('conv backward', 0.0):.0f} (dx + dW)")
            elif r["framework"] == "torch" and group == "conv backward dW":
                cells.append("–")
            else:
                cells.append(f"{g.get(group, 0.0):.0f}")
        lines.append(f"| {group} | " + " | ".join(cells) + " |")
    lines.append("| **step wall time while profiled** | "
                 + " | ".join(f"**{r['step_wall_ms']:.0f}**" for r in results) + " |")
    lines.append("| summed operation time (thread-ms / wall-ms) | "
                 + " | ".join(f"{sum(r['groups'].values()):.0f}" for r in results) + " |")
    return "\n".join(lines)


def shape_table(results: list[dict[str, Any]], top: int = 12) -> str:
    """Markdown: the convolutions by shape (forward / backward ms of the step, apportioned like
    ``table``), biggest first."""
    keys: collections.Counter = collections.Counter()
    scales = [r["step_wall_ms"] / (sum(r["groups"].values()) or 1.0) for r in results]
    for r, scale in zip(results, scales, strict=True):
        for k, v in r["conv_shapes"].items():
            keys[k] += scale * sum(v.values())
    heads = [r["framework"] + (f" ({r['conv_method']})" if "conv_method" in r else "")
             for r in results]
    lines = ["| conv (k, in→out, at) | " + " | ".join(f"{h} fwd / bwd" for h in heads) + " |",
             "|---|" + "---:|" * len(results)]
    for k, _ in keys.most_common(top):
        cells = []
        for r, scale in zip(results, scales, strict=True):
            v = r["conv_shapes"].get(k, {})
            cells.append(f"{scale * v.get('forward', 0.0):.0f} / "
                         f"{scale * v.get('backward', 0.0):.0f}")
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--case", default="train_8x128x192",
                   help="train_4x64x96 | train_8x128x192 | train_2x320x320")
    p.add_argument("--steps", type=int, default=3, help="profiled steps (after two warm-ups)")
    from sfs_jax.models.conv import CONV_METHODS

    p.add_argument("--conv-method", action="append", default=None, choices=CONV_METHODS,
                   help="our convolution formulation(s) to profile; repeatable")
    p.add_argument("--no-torch", action="store_true", help="profile ours only")
    p.add_argument("--json", default=None, help="also write the results to this file")
    p.add_argument("--worker", choices=("jax", "torch"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    methods = args.conv_method or ["auto"]
    if args.worker == "jax":
        print(json.dumps(_jax_worker(args.case, args.steps, methods[0])))
        return
    if args.worker == "torch":
        print(json.dumps(_torch_worker(args.case, args.steps)))
        return
    jobs = [("jax", m) for m in methods] + ([] if args.no_torch else [("torch", None)])
    results = []
    for framework, method in jobs:
        cmd = [sys.executable, "-m", "sfs_jax.benchmarks.step_profile", "--worker", framework,
               "--case", args.case, "--steps", str(args.steps)]
        if method:
            cmd += ["--conv-method", method]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            sys.exit(f"step_profile: the {framework} worker failed: "
                     + (proc.stderr or proc.stdout).strip().splitlines()[-1])
        results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    print(f"case {args.case}, {args.steps} profiled steps per worker\n")
    print(table(results) + "\n")
    print(shape_table(results) + "\n")
    summary = {"case": args.case, "steps": args.steps, "results": results}
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(summary, f, indent=1)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
