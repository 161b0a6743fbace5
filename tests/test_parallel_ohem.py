"""OHEM under 'shard_map' and 'pmap' selects hard pixels per device (as ``sfs_jax.parallel``
documents) and under 'jit' over the global batch: each mode's loss, gradients and BatchNorm
statistics on eight simulated devices against one-device references (``ohem_worker.py``), on a
batch where per-device and global selection really differ (some devices take OHEM's n_min
fallback, the others their hard pixels)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from _xla import with_xla_flag

WORKER = Path(__file__).with_name("ohem_worker.py")
TOL = 1e-6  # float64 model; the losses themselves are float32


@pytest.fixture(scope="module")
def result(tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("ohem")
    out = tmp / "result.json"
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=with_xla_flag("--xla_force_host_platform_device_count=8"))
    proc = subprocess.run([sys.executable, str(WORKER), str(out)], env=env, capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    return json.loads(out.read_text())


def test_the_batch_separates_per_device_from_global_selection(result):
    assert result["devices"] == 8
    assert result["fallback_devices"] == [False] * 4 + [True] * 4
    assert result["global_fallback"] is False
    assert result["per_device_vs_global_loss"] > 1e-2
    assert result["per_device_vs_global_grads"] > 1e-2


@pytest.mark.parametrize("mode", ["shard_map", "pmap"])
def test_sharded_modes_match_the_per_device_reference(result, mode):
    r = result[mode]
    assert r["step"] == 1
    for key in ("loss", "grads", "batch_stats"):
        assert r[key] <= TOL, (mode, key, r)


def test_jit_matches_the_global_reference(result):
    r = result["jit"]
    for key in ("loss", "grads", "batch_stats"):
        assert r[key] <= TOL, ("jit", key, r)
