"""sfs_jax: street floor segmentation (real-time SS networks + DCRM) in JAX/Flax."""

__version__ = "0.1.0"
