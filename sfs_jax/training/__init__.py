"""Training tools: ``train`` (the training loop and its command) and ``evaluate`` (a workdir's
checkpoint on a split)."""
