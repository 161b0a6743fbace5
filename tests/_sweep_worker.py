"""A sweep worker with a fake trainer, for the multi-worker tests: ``python tests/_sweep_worker.py
SWEEP_FILE --workdir DIR …`` (the sweep command's own arguments).

The fake run writes config.json, marks itself started (``progress``), sleeps ``FAKE_DELAY``
seconds (``FAKE_SLOW_SEED``'s runs sleep long on their first attempt, so a test can kill the
worker inside one) and writes an eval.json whose mIoU depends only on the config, saying whether
it resumed an earlier attempt.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from sfs_jax import config as config_lib
from sfs_jax.studies import sweep_cli


def fake_run(config, workdir) -> None:
    workdir = Path(workdir)
    (workdir / "config.json").write_text(config_lib.to_json(config))
    progress = workdir / "progress"
    resumed = progress.exists()
    progress.write_text("started")
    delay = float(os.environ.get("FAKE_DELAY", "0.2"))
    if config.seed == int(os.environ.get("FAKE_SLOW_SEED", "-1")) and not resumed:
        delay = 120.0
    time.sleep(delay)
    miou = 0.5 + 0.01 * config.seed + (0.1 if config.model.name == "swiftnet" else 0.0)
    (workdir / "eval.json").write_text(json.dumps(
        {"miou": miou, "iou": {"a": miou, "b": 1 - miou}, "num_images": 2, "resumed": resumed}))


if __name__ == "__main__":
    sys.exit(sweep_cli.main(sys.argv[1:], run_fn=fake_run))
