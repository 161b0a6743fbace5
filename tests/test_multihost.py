"""Two local processes form one jax.distributed CPU job (gloo collectives, two devices each) and
train a tiny conv + BatchNorm net with DCRM on process-local data in every parallel mode, with
two micro-batches per step.

Both processes must end with identical parameters, equal to one process holding the whole global
batch; evaluation must return the whole confusion matrix and the global batch's predictions on
both. Skipped (not failed) only where gloo CPU collectives are unavailable.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import parallel_worker as w
import pytest
from _xla import with_xla_flag

from sfs_jax import parallel

WORKER = Path(__file__).with_name("parallel_worker.py")
STEPS, BATCH, SIZE, ACCUM = 2, 8, 16, 2  # 4 devices × 2 rows, as 2 micro-batches of 1
TIMEOUT = 900


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(tmp_path: Path) -> list[Path]:
    port = _free_port()
    procs, outs = [], []
    for i in range(2):
        out = tmp_path / f"process{i}.json"
        env = dict(os.environ, JAX_PLATFORMS="cpu",
                   XLA_FLAGS=with_xla_flag("--xla_force_host_platform_device_count=2"),
                   SFS_COORDINATOR=f"127.0.0.1:{port}", SFS_NUM_PROCESSES="2",
                   SFS_PROCESS_ID=str(i))
        cmd = [sys.executable, str(WORKER), "multihost", str(out), "--steps", str(STEPS),
               "--batch", str(BATCH), "--size", str(SIZE), "--grad-accum", str(ACCUM)]
        procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True))
        outs.append(out)
    logs = []
    try:
        for p in procs:
            logs.append(p.communicate(timeout=TIMEOUT)[0])
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        pytest.fail(f"two-process job did not finish in {TIMEOUT}s")
    if any("GLOO_UNAVAILABLE" in log for log in logs):
        pytest.skip("gloo CPU collectives are not available in this jaxlib")
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, log[-4000:]
    return outs


def test_two_processes_train_to_identical_parameters(tmp_path):
    outs = _launch(tmp_path)
    reports = [json.loads(o.read_text()) for o in outs]
    arrays = [np.load(o.with_suffix(".npz")) for o in outs]
    for i, r in enumerate(reports):
        assert r["joined"] and r["process_index"] == i and r["process_count"] == 2
        assert r["devices"] == 4 and r["local_devices"] == 2

    tc, tx = w.train_config(), w.make_tx()
    state = w.random_state(w.make_model("tiny", None), tx, SIZE)
    batches = w.make_batches(STEPS, BATCH, SIZE)
    ref, ref_metrics = w.reference_run("tiny", state, batches, tx=tx, tc=tc, grad_accum=ACCUM,
                                       devices=4)
    ref_leaves = jax.tree_util.tree_leaves((ref.params, ref.batch_stats))
    ref_cm, ref_pred = w.reference_eval("tiny", ref, batches[0])

    for mode in parallel.MODES:
        for r in reports:
            assert r[mode]["finite"] and r[mode]["step"] == STEPS
            np.testing.assert_allclose(r[mode]["losses"], [m["loss"] for m in ref_metrics],
                                       rtol=1e-5)
        for j, leaf in enumerate(ref_leaves):
            a, b = arrays[0][f"{mode}/{j}"], arrays[1][f"{mode}/{j}"]
            np.testing.assert_array_equal(a, b)  # the two processes hold the same model
            assert np.abs(a - leaf).max() <= 1e-5 * np.abs(leaf).max(), (mode, j)
        for a in arrays:
            np.testing.assert_array_equal(a[f"{mode}/cm"], ref_cm)
            np.testing.assert_array_equal(a[f"{mode}/pred"], ref_pred)
