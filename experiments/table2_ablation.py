"""Table 2 of the paper: what each part of DCRM brings, on BiSeNet, five seeds each.

Rows: the vanilla network; DCRM (dynamic per-pixel filter + ASN); the paper's static row, PUDF
"replaced with a simple convolution" (a learned 3×3 convolution on the scores, no pooling, ASN
kept); DCRM without ASN; and a fifth row that is not the paper's: the pooled path with one learned
C×C matrix shared by all pixels. The same rows as ``table2_synthetic.py`` (tests/test_sweep.py
checks it), on the paper's base config:

    python -m sfs_jax.sweep experiments/table2_ablation.py --set data.root=/data/sfs   # 25 runs
"""


def get_sweep():
    dcrm = {"model.dcrm.enabled": True, "model.dcrm.filter": "dynamic", "model.dcrm.asn": True}
    return {
        "name": "table2_ablation",
        "description": "DCRM ablation on BiSeNet: static 3x3 conv, no ASN, pooled shared matrix",
        "base": "configs/sfs_paper.py",
        "fixed": {"model.name": "bisenet"},
        # Labelled entries: the label names the row and the run folder.
        "runs": {
            "vanilla": {"model.dcrm.enabled": False},
            "DCRM": dcrm,
            "static conv 3x3": {**dcrm, "model.dcrm.filter": "conv", "model.dcrm.conv_kernel": 3},
            "DCRM without ASN": {**dcrm, "model.dcrm.asn": False},
            "pooled shared matrix": {**dcrm, "model.dcrm.filter": "static"},
        },
        "seeds": [0, 1, 2, 3, 4],
        "group_by": None,  # one row per labelled entry
    }
