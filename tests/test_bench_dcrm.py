"""The DCRM component benchmark: its filter alternatives compute DCRM's T; the CLI prints JSON."""

from __future__ import annotations

import json

import jax
import numpy as np

from sfs_jax.benchmarks import dcrm as bench_dcrm
from sfs_jax.models import dcrm


def _reference_t(h, p, kernel):
    """NumPy: W = h @ A per pixel, reshaped C×C, then T_i = Σ_j W_ij P_j."""
    c = p.shape[-1]
    w = (np.asarray(h) @ np.asarray(kernel)).reshape(*h.shape[:-1], c, c)
    return np.einsum("...ij,...j->...i", w, np.asarray(p))


def test_filter_alternatives_equal_the_materialised_filter():
    pool, c, k = 4, 5, 3
    keys = jax.random.split(jax.random.key(0), 3)
    z = jax.random.normal(keys[0], (2, 8, 12, c))
    h = jax.random.normal(keys[1], (2, 8, 12, k))
    kernel = jax.random.normal(keys[2], (k, c * c))
    p_near = dcrm.pudf_pool(z, pool, "nearest")
    pooled = np.asarray(z).reshape(2, 2, pool, 3, pool, c).max(axis=(2, 4))
    nearest, _ = bench_dcrm.parts(8, 12, c, k, pool)["pooled-grid product, nearest upsampling"]
    np.testing.assert_allclose(nearest(h, pooled, kernel, np.zeros(c * c, np.float32)),
                               _reference_t(h, p_near, kernel), rtol=1e-5, atol=1e-5)
    p = dcrm.pudf_pool(z, pool)
    np.testing.assert_allclose(bench_dcrm.outer_product(h, p, kernel),
                               _reference_t(h, p, kernel), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(dcrm.dynamic_filter(np.asarray(h) @ np.asarray(kernel), p),
                               _reference_t(h, p, kernel), rtol=1e-5, atol=1e-5)


def test_cli_times_every_part(capsys):
    assert bench_dcrm.main(["--height", "16", "--width", "24", "--hidden", "4", "--pool", "4",
                            "--runs", "1"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["height"] == 16 and len(out["ms"]) == 10
    assert all(v > 0 for v in out["ms"].values())


def test_train_steps_time_the_same_gradient_at_every_tile(capsys):
    steps = bench_dcrm.train_steps(2, 12, 16, 5, 4, 4, [None, 0, 3])
    assert list(steps) == ["DCRM train step, tile=auto (untiled)",
                           "DCRM train step, tile=0 (untiled)",
                           "DCRM train step, tile=3 (3 rows per band)"]
    grads = [fn(*args) for fn, args in steps.values()]
    for g in grads[1:]:
        for a, b in zip(jax.tree_util.tree_leaves(grads[0]), jax.tree_util.tree_leaves(g),
                        strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    assert bench_dcrm.main(["--height", "12", "--width", "16", "--hidden", "4", "--pool", "4",
                            "--runs", "1", "--warmup", "0", "--batch", "2",
                            "--train-tiles", "auto", "3"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["train_batch"] == 2
    assert {k for k in out["ms"] if k.startswith("DCRM train")} == {
        "DCRM train step, tile=auto (untiled)", "DCRM train step, tile=3 (3 rows per band)"}


def test_train_tiles_reject_a_bad_value():
    import pytest

    with pytest.raises(SystemExit):
        bench_dcrm.parse_args(["--train-tiles", "wide"])


def test_train_parts_give_finite_gradients_of_every_input_and_the_cli_times_them(capsys):
    parts = bench_dcrm.train_parts(2, 12, 16, 5, 4, 4)
    assert len(parts) == 5 and all(k.startswith("train part: ") for k in parts)
    for name, (fn, args) in parts.items():
        grads = fn(*args)
        assert len(grads) == len(args), name
        for g, a in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(args),
                        strict=True):
            assert g.shape == a.shape and bool(np.all(np.isfinite(g))), name
    assert bench_dcrm.main(["--height", "12", "--width", "16", "--hidden", "4", "--pool", "4",
                            "--runs", "1", "--warmup", "0", "--batch", "2",
                            "--train-parts"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {k for k in out["ms"] if k.startswith("train part: ")} == set(parts)
    assert all(v > 0 for v in out["ms"].values())


def test_op_labels_name_the_einsum_or_the_convolution():
    from sfs_jax.benchmarks.step_profile import parse_hlo
    z = jax.numpy.zeros((1, 40, 48, 5))
    module = dcrm.DCRM(5, hidden=(4,), pool=4, tile=8)
    variables = module.init(jax.random.key(0), z)
    hlo = parse_hlo(jax.jit(module.apply).lower(variables, z).compile().as_text())
    labels = {bench_dcrm.op_label(info) for info in hlo.values()}
    assert any(label.startswith("conv3x3s1_5-4_at") for label in labels)
    assert any("->" in label and label.endswith("dot_general") for label in labels)
    assert not any("DCRM/" in label or "checkpoint/" in label for label in labels)


def test_aggregate_ops_means_per_call_and_leaves_loops_out():
    hlo = {name: {"name": name, "opcode": op, "shape": "f32[4]", "op_names": names, "calls": []}
           for name, op, names in [
               ("fusion.1", "fusion", ["jit(f)/DCRM/while/body/checkpoint/brsk,kn->brsn/dot"]),
               ("conv.2", "convolution", ["jit(f)/DCRM/conv3x3s1_5-4_at12x16/conv_general"]),
               ("dot.3", "dot", []), ("while.4", "while", ["jit(f)/DCRM/while"])]}
    events = [("fusion.1", 3000.0), ("fusion.1", 3000.0), ("conv.2", 1000.0),
              ("while.4", 9000.0), ("dot.3", 500.0), ("not-an-instruction", 7.0)] * 2
    ops = bench_dcrm.aggregate_ops(hlo, events, calls=2, top=2)
    assert [(o["instruction"], o["op"], o["ms"], o["count"]) for o in ops] == [
        ("fusion.1", "brsk,kn->brsn/dot", 6.0, 2),
        ("conv.2", "conv3x3s1_5-4_at12x16/conv_general", 1.0, 1),
        ("(other)", "1 more", 0.5, 0)]
    assert bench_dcrm.op_label(hlo["dot.3"]) == "dot f32[4]"


def test_profile_lists_the_module_operations():
    import subprocess
    import sys

    import pytest
    pytest.importorskip("xprof")
    proc = subprocess.run([sys.executable, "-m", "sfs_jax.benchmarks.dcrm", "--height", "40",
                           "--width", "48", "--num-classes", "5", "--hidden", "4", "--pool", "4",
                           "--runs", "1", "--profile"],
                          capture_output=True, text=True, check=True, timeout=300)
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["wall_ms"] > 0 and out["ops"]
    assert any(op["op"].startswith("conv3x3s1_5-4") or "->" in op["op"] for op in out["ops"])
