"""The benchmark CLI on a tiny registered network: JSON last, required keys, consistent numbers."""

from __future__ import annotations

import json

import flax.linen as nn
import jax.numpy as jnp
import pytest
from _model_helpers import StandInNet

from sfs_jax import cli, models, timing
from sfs_jax.benchmarks import model as benchmark


class _TinyNet(StandInNet):
    """One strided conv: logits at stride 2, no auxiliary heads (compiles in a blink)."""

    @nn.compact
    def __call__(self, x, train):
        x = nn.Conv(self.width, (3, 3), strides=2, dtype=self.dtype)(x)
        return nn.Conv(self.num_classes, (1, 1), dtype=self.dtype)(nn.relu(x)), ()


if "tiny_bench" not in models.MODELS:
    models.register("tiny_bench")(_TinyNet)

ARGS = ["--model", "tiny_bench", "--height", "64", "--width", "64", "--runs", "2", "--warmup",
        "1", "--matmul-size", "64", "--config.model.dcrm.hidden=(4,)"]


def last_json(capsys) -> dict:
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) > 1  # a human table first
    return json.loads(lines[-1])


def test_benchmark_prints_json_last_with_required_keys(capsys):
    assert benchmark.main([*ARGS, "--compare-vanilla"]) == 0
    out = last_json(capsys)
    for key in ("model", "height", "width", "batch", "latency_ms", "fps"):
        assert key in out
    assert (out["model"], out["height"], out["width"], out["batch"]) == ("tiny_bench", 64, 64, 1)
    assert out["output_shape"] == [1, 64, 64, 11]
    assert out["latency_min_ms"] <= out["latency_ms"] <= out["latency_max_ms"]
    assert out["fps"] == pytest.approx(1e3 / out["latency_ms"])
    assert out["flops"] > 0 and out["matmul"]["gflop_per_s"] > 0
    assert out["fraction_of_matmul"] == pytest.approx(out["gflop_per_s"]
                                                      / out["matmul"]["gflop_per_s"])
    van = out["vanilla"]
    assert out["dcrm"]["enabled"] and not van["dcrm"]["enabled"]
    # DCRM's generator: 3×3 conv 11→4 (no bias) + BN(4) + 1×1 conv 4→121 with bias.
    assert out["dcrm_params"] == 3 * 3 * 11 * 4 + 2 * 4 + 4 * 121 + 121
    assert out["flops"] > van["flops"]
    assert out["dcrm_overhead"] == pytest.approx(out["latency_ms"] / van["latency_ms"] - 1)
    assert out["fps_drop"] == pytest.approx(van["fps"] - out["fps"])


def test_benchmark_batch_dtype_and_bad_key(capsys):
    assert benchmark.main([*ARGS, "--batch", "2", "--dtype", "bfloat16",
                           "--config.model.dcrm.enabled=False"]) == 0
    out = last_json(capsys)
    assert out["batch"] == 2 and out["dtype"] == "bfloat16" and "vanilla" not in out
    assert out["fps"] == pytest.approx(2e3 / out["latency_ms"])
    assert out["output_shape"] == [2, 64, 64, 11]
    assert benchmark.main([*ARGS, "--config.model.nope=1"]) == 2
    assert "model.nope" in capsys.readouterr().err


def test_config_flags_are_split_from_the_rest():
    config_args, rest = cli.split_config_args(
        ["--model", "x", "--config.train.lr=0.1", "--config.data.crop", "(8,8)", "--runs", "3"])
    assert rest == ["--model", "x", "--runs", "3"]
    assert config_args == ["--config.train.lr=0.1", "--config.data.crop", "(8,8)"]


def test_interleaved_rounds_rotate_order():
    calls = []
    cands = {n: (lambda n=n: calls.append(n) or jnp.zeros(()), ()) for n in "abc"}
    times = timing.time_interleaved(cands, runs=2, warmup=1)
    assert calls == list("abc" "bca" "cab")
    assert {k: len(v) for k, v in times.items()} == {"a": 2, "b": 2, "c": 2}


#: a tiny network, batch and scene for the training-step benchmarks
TINY_TRAIN = ["--config.model.name=tiny_bench", "--config.model.dcrm.hidden=(4,)",
              "--config.data.crop=(16,16)", "--config.data.batch_size=2",
              "--config.data.synthetic_size=(16,16)"]


def test_seeds_benchmark_reports_vmapped_against_sequential(capsys):
    assert benchmark.main(["--what", "seeds", "--seeds", "2", "--runs", "1", "--warmup", "1",
                           *TINY_TRAIN]) == 0
    out = last_json(capsys)
    assert (out["what"], out["seeds"], out["batch"]) == ("seeds", 2, 2)
    for batching in ("vmap", "map"):
        assert out[f"{batching}_speedup"] == pytest.approx(out["sequential_ms_per_step"]
                                                           / out[f"{batching}_ms_per_step"])
        assert out[f"{batching}_images_per_s"] == pytest.approx(
            4e3 / out[f"{batching}_ms_per_step"])
    assert out["latency_ms"] == out[f"{out['best_batching']}_ms_per_step"]


def test_dcrm_train_benchmark_times_both_networks_on_one_batch(capsys):
    assert benchmark.main(["--what", "dcrm-train", "--runs", "2", "--warmup", "1",
                           *TINY_TRAIN]) == 0
    out = last_json(capsys)
    assert (out["what"], out["batch"], out["height"], out["dcrm_tiled"]) == (
        "dcrm-train", 2, 16, False)
    assert out["dcrm_to_vanilla"] == pytest.approx(out["dcrm_ms_per_step"]
                                                   / out["vanilla_ms_per_step"])
    assert out["vanilla_ms_per_step"] > 0 and out["latency_ms"] == out["dcrm_ms_per_step"]


def test_dtype_train_benchmark_times_both_dtypes_on_one_batch(capsys):
    assert benchmark.main(["--what", "dtype-train", "--runs", "2", "--warmup", "1",
                           *TINY_TRAIN]) == 0
    out = last_json(capsys)
    assert (out["what"], out["batch"], out["width"]) == ("dtype-train", 2, 16)
    assert out["bfloat16_to_float32"] == pytest.approx(out["bfloat16_ms_per_step"]
                                                       / out["float32_ms_per_step"])
    assert out["float32_ms_per_step"] > 0 and out["latency_ms"] == out["bfloat16_ms_per_step"]
