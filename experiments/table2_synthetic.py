"""Table 2 on the synthetic benchmark: BiSeNet, five rows × five seeds, paired by seed.

Rows: vanilla; DCRM (dynamic filter + ASN); the paper's static row, PUDF "replaced with a simple
convolution" (a learned 3×3 convolution on the scores, no pooling, ASN kept); DCRM without ASN;
and a fifth row that is not the paper's: the pooled path with one learned C×C matrix shared by
all pixels. For a given seed every row starts from the same backbone weights and sees the same
training scenes in the same order (tests/test_study.py), so rows are compared seed by seed:

    python -m sfs_jax.sweep experiments/table2_synthetic.py --set train.steps=BUDGET \\
        --workdir workdirs/sweeps/table2_synthetic
    python -m sfs_jax.studies.stats workdirs/sweeps/table2_synthetic --baseline vanilla

The budget (``train.steps``) is chosen on val (docs/RESULTS.md, which runs these rows at 3,200
steps, not yet converged); the base's 3,000 is only a default.
"""


def get_sweep():
    dcrm = {"model.dcrm.enabled": True, "model.dcrm.filter": "dynamic", "model.dcrm.asn": True}
    return {
        "name": "table2_synthetic",
        "description": "DCRM ablation on BiSeNet, synthetic benchmark 128x192, seed-paired",
        "base": "configs/synthetic_bench.py",
        "fixed": {"model.name": "bisenet"},
        "runs": {
            "vanilla": {"model.dcrm.enabled": False},
            "DCRM": dcrm,
            "static conv 3x3": {**dcrm, "model.dcrm.filter": "conv", "model.dcrm.conv_kernel": 3},
            "DCRM without ASN": {**dcrm, "model.dcrm.asn": False},
            "pooled shared matrix": {**dcrm, "model.dcrm.filter": "static"},
        },
        "seeds": [0, 1, 2, 3, 4],
        "group_by": None,
    }
