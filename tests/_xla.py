"""XLA flags for test processes: the suite's own, plus one a subprocess adds (a device count)."""

from __future__ import annotations

import os

#: Compile-time over run-time: the suite's programs are small and many, and at LLVM -O0 XLA:CPU
#: compiles them about 22 % faster (the whole suite and its 16 compile-heaviest tests alike;
#: docs/BENCHMARKS.md, "The test suite"); the values do not change (no fast-math either way), and
#: the parity tests against PyTorch hold at the same tolerances.
SUITE_FLAGS = "--xla_backend_optimization_level=0"


def with_xla_flag(flag: str) -> str:
    """This process's ``XLA_FLAGS`` (the suite's) with ``flag`` added, for a subprocess's env."""
    return f"{os.environ.get('XLA_FLAGS', '')} {flag}".strip()
