"""Choosing the built-in default run: scene size, batch, steps and learning rate within 5 minutes.

The default (``python -m sfs_jax.train`` with no flags) is a newcomer's first picture, so it should
learn the curbs within about five minutes of a 2-core CPU. Each screening candidate fits that
wall-clock budget at its own step time (docs/BENCHMARKS.md, "The default run"); all train on
unbounded synthetic scenes and are judged on the same 64 val scenes of their own size, one seed
each:

    python -m sfs_jax.sweep experiments/default_run.py --workdir workdirs/sweeps/default_run
    python -m sfs_jax.studies.budget workdirs/sweeps/default_run/*/seed=0 --out DIR

Val mIoU decides; test is not looked at. One seed per candidate picked the scenes, batch, rate
and scale range; the step count was then chosen over seeds 0–2 of the README command (the
traversable curb's IoU swings by up to 31 points between evaluations at this budget, so one seed
cannot choose it; the 650- and 750-step candidates below are that check, the 750-step one over
five minutes):

    for s in 0 1 2; do for n in 500 650 750; do
      python -m sfs_jax.train --workdir W/steps=$n/seed=$s --config.seed=$s --config.train.steps=$n
    done; done

(files in ``docs/results/default_run/seeds/``). The chosen run is ``CHOSEN``:
``sfs_jax.config.DEFAULT_RUN`` makes the command line's default equal to its config
(tests/test_default_run.py).
"""

CHOSEN = "64x96 b8 lr0.02 650 scale0.75-1.5"


def _scenes(size: tuple[int, int], batch: int) -> dict:
    return {"data.synthetic_size": size, "data.crop": size, "data.batch_size": batch}


def get_sweep():
    return {
        "name": "default_run",
        "description": "the built-in default's scene size, batch, steps and learning rate",
        "base": "sfs_jax/config.py",
        "fixed": {
            "data.source": "synthetic_stream",
            "data.synthetic_count": 64,
            "data.scale_range": (0.5, 2.0),
            "train.eval_every": 100,
            "train.checkpoint_every": 100,
            "train.log_every": 50,
        },
        "runs": {
            "64x96 b8 lr0.02 500": {**_scenes((64, 96), 8), "train.lr": 0.02, "train.steps": 500},
            "96x144 b4 lr0.01 500": {**_scenes((96, 144), 4), "train.lr": 0.01, "train.steps": 500},
            "96x144 b4 lr0.02 500": {**_scenes((96, 144), 4), "train.lr": 0.02, "train.steps": 500},
            "96x144 b8 lr0.02 260": {**_scenes((96, 144), 8), "train.lr": 0.02, "train.steps": 260},
            "64x96 b8 lr0.01 500": {**_scenes((64, 96), 8), "train.lr": 0.01, "train.steps": 500},
            "64x96 b4 lr0.01 800": {**_scenes((64, 96), 4), "train.lr": 0.01, "train.steps": 800},
            **{f"64x96 b8 lr0.02 {n} scale0.75-1.5": {**_scenes((64, 96), 8), "train.lr": 0.02,
                                                      "train.steps": n,
                                                      "data.scale_range": (0.75, 1.5)}
               for n in (500, 650, 750)},  # 650 and 750: the seed check
        },
        "seeds": [0],
        "group_by": None,
    }
