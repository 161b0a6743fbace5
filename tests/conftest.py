"""Shared test settings: one CPU device per process (multi-device tests start their own process)."""

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
from _xla import SUITE_FLAGS, with_xla_flag  # noqa: E402  (pytest puts tests/ on sys.path)

if SUITE_FLAGS not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = with_xla_flag(SUITE_FLAGS)
# Many tests compile the same networks (in this process and in subprocesses): JAX's persistent
# compilation cache turns the repeats into cache hits. Inherited by the subprocesses via the env.
_CACHE = Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax-compilation-cache"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import pytest  # noqa: E402

pytest.register_assert_rewrite("_model_helpers")

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
CAMVID = SHARED_DATA / "CamVid"


@pytest.fixture
def camvid_root() -> Path:
    if not (CAMVID / "train.txt").is_file():
        pytest.skip(f"CamVid not found at {CAMVID}")
    return CAMVID
