"""Torch is an optional extra: without it every test module still collects (the torch tests skip
instead of erroring). Checked in a subprocess where ``import torch`` fails."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent
# The modules that use torch; a collection error in any of them fails the whole CI run.
TORCH_MODULES = ["test_predictor.py", "test_weights.py", "test_erfpspnet.py",
                 "test_model_values.py", "test_bisenet_parity.py", "test_swiftnet_parity.py",
                 "test_dcrm_grad.py"]


def test_torch_modules_collect_without_torch():
    code = ("import sys; sys.modules['torch'] = None; import pytest; "
            "sys.exit(pytest.main(['-q', '--collect-only', '-p', 'no:cacheprovider', "
            f"*{[str(TESTS / m) for m in TORCH_MODULES]!r}]))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=TESTS.parent, env=dict(os.environ, JAX_PLATFORMS="cpu"),
                          timeout=300)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-3000:]
    assert "ERROR" not in out, out[-3000:]  # pytest's "ERROR collecting ..."
    # test_predictor.py keeps its torch-free tests; only the PyTorch comparison is skipped there
    assert "test_predictor.py::test_from_workdir_restores_the_trained_checkpoint" in out
