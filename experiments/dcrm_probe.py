"""The DCRM probe: a trained vanilla BiSeNet frozen, only DCRM variants trained on its
scores, five seeds each. The frozen net runs in inference mode (its BatchNorm statistics are
used, never updated) and gets no update at all (``train.trainable=dcrm``); DCRM starts at the
identity, so step 0 is exactly the vanilla network.

    python -m sfs_jax.sweep experiments/dcrm_probe.py \\
        --set model.init_from=workdirs/probe/vanilla --workdir workdirs/sweeps/dcrm_probe
    python -m sfs_jax.studies.stats workdirs/sweeps/dcrm_probe \
        --baseline-eval workdirs/probe/vanilla/eval.json

``model.init_from`` must name a finished vanilla run of ``configs/synthetic_bench.py`` (its best
checkpoint is loaded). The before is that run's own val evaluation (the same val scenes; DCRM at
init is the identity, so a frozen net with an untrained DCRM scores exactly that), paired with
every seed by ``--baseline-eval``.
"""


def get_sweep():
    dcrm = {"model.dcrm.enabled": True, "model.dcrm.filter": "dynamic", "model.dcrm.asn": True}
    return {
        "name": "dcrm_probe",
        "description": "frozen vanilla BiSeNet, only DCRM variants trained on its scores",
        "base": "configs/synthetic_bench.py",
        "fixed": {"model.name": "bisenet", "train.trainable": "dcrm", "train.aux_weight": 0.0,
                  "train.steps": 300, "train.warmup": 20, "train.eval_every": 100,
                  "train.checkpoint_every": 100},
        "runs": {
            "DCRM": dcrm,
            "DCRM without ASN": {**dcrm, "model.dcrm.asn": False},
            "static conv 3x3": {**dcrm, "model.dcrm.filter": "conv", "model.dcrm.conv_kernel": 3},
            "pooled shared matrix": {**dcrm, "model.dcrm.filter": "static"},
        },
        "seeds": [0, 1, 2, 3, 4],
        "group_by": None,
    }
