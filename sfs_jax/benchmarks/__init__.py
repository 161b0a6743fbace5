"""Benchmarks: every timing program of the package (model, loader, seeds, DCRM, losses,
scale-out); each prints one JSON object last. Timing itself is :mod:`sfs_jax.timing`."""
