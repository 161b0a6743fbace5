"""The speed benchmarks' own logic (torch_compare, gpu): arguments, rounds, the loss they time."""

import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax import losses
from sfs_jax.benchmarks import gpu, torch_compare


def test_parse_args_rejects_unknown_cases():
    args = torch_compare.parse_args(["--cases", "train_4x64x96", "--rounds", "3"])
    assert args.cases == ["train_4x64x96"] and args.rounds == 3
    with pytest.raises(SystemExit):
        torch_compare.parse_args(["--cases", "train_1x1x1"])
    with pytest.raises(SystemExit):
        torch_compare.parse_args(["--rounds", "0"])


def test_rotate_rounds_times_every_variant_each_round_in_rotating_order():
    calls = []
    fns = {k: (lambda k=k: calls.append(k)) for k in "abc"}
    times = torch_compare.rotate_rounds(fns, rounds=3, warmup=0)
    assert {k: len(v) for k, v in times.items()} == {"a": 3, "b": 3, "c": 3}
    assert calls == list("abc") + list("bca") + list("cab")


def test_torch_ohem_equals_ours():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(0)
    logits = rng.standard_normal((2, 11, 8, 12)).astype(np.float32) * 3
    labels = rng.integers(0, 11, (2, 8, 12))
    labels[:, :2] = 255
    ours = losses.ohem_cross_entropy(jnp.asarray(logits.transpose(0, 2, 3, 1)),
                                     jnp.asarray(labels))
    theirs = torch_compare.torch_ohem(torch, torch.from_numpy(logits), torch.from_numpy(labels))
    np.testing.assert_allclose(float(ours), float(theirs), rtol=1e-5)
    # Few hard pixels: both keep the valid/16 largest losses.
    easy = np.where(np.arange(11)[None, :, None, None] == labels[:, None], 20.0, 0.0)
    easy = easy.astype(np.float32)
    easy[0, :, 5, :4] = 0.0  # four hard pixels (p = 1/11), fewer than valid/16 = 9
    ours = losses.ohem_cross_entropy(jnp.asarray(easy.transpose(0, 2, 3, 1)), jnp.asarray(labels))
    theirs = torch_compare.torch_ohem(torch, torch.from_numpy(easy), torch.from_numpy(labels))
    np.testing.assert_allclose(float(ours), float(theirs), rtol=1e-5, atol=1e-6)


def test_gpu_settings_from_environment(monkeypatch):
    monkeypatch.setenv("SFS_GPU_TINY", "1")
    monkeypatch.setenv("SFS_GPU_NETS", "bisenet")
    s = gpu._settings()
    assert s["tiny"] and s["nets"] == ["bisenet"] and s["forward"] == (1, 64, 128)
    monkeypatch.delenv("SFS_GPU_TINY")
    monkeypatch.delenv("SFS_GPU_NETS")
    s = gpu._settings()
    assert s["forward"] == (1, 640, 1280) and s["train"] == (12, 640, 640)
    assert "swiftnet" in s["nets"]
    monkeypatch.setenv("SFS_GPU_NETS", "nonet")
    with pytest.raises(SystemExit, match="nonet"):
        gpu._settings()


def test_alternate_reports_the_folded_inference_ratio_per_alternation():
    args = torch_compare.parse_args(["--cases", "eval_1x640x1280", "--alternations", "3"])
    medians = iter([{"jax": 80.0, "jax_folded": 76.0}, {"torch": 100.0},
                    {"torch": 100.0}, {"jax": 90.0, "jax_folded": 81.0},
                    {"jax": 70.0, "jax_folded": 63.0}, {"torch": 100.0}])
    calls = []

    def spawn(framework, case, _args):
        calls.append(framework)
        return {"median_ms": next(medians)}

    row = torch_compare.alternate("eval_1x640x1280", args, spawn)
    assert calls == ["jax", "torch", "torch", "jax", "jax", "torch"]
    assert row["ratios"] == [0.8, 0.9, 0.7] and row["ratio"] == 0.8
    assert row["ratio_folded"] == 0.76 and "ratio_xla_conv" not in row


def test_conv_grads_variants_time_the_same_gradients(monkeypatch):
    from sfs_jax.benchmarks import conv_grads
    from sfs_jax.models import conv as conv_lib

    # bands forced where the shipped rule picks them, so that 'matmul_grads' differs from 'taps'
    monkeypatch.setattr(conv_lib, "choose_weight_grad", lambda *a: 2)
    shape = ((1, 6, 5, 3), (3, 3, 3, 4), (1, 1), ((1, 1), (1, 1)), (1, 1), 1)
    grads = {v: conv_grads.grad_fn(shape, v)() for v in conv_grads.VARIANTS}
    for variant, (dx, dk) in grads.items():
        np.testing.assert_allclose(dx, grads["xla"][0], rtol=1e-5, atol=1e-4, err_msg=variant)
        np.testing.assert_allclose(dk, grads["xla"][1], rtol=1e-5, atol=1e-4, err_msg=variant)
