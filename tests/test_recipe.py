"""The paper's training recipe as the code holds it: ``configs/sfs_paper.py`` value by value
against DESIGN.md's recipe, its learning-rate schedule at the named points, and the weight decay
of the real BiSeNet + DCRM tree (which leaves decay, and that the optimiser decays exactly those).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax import config as config_lib
from sfs_jax import models
from sfs_jax.classes import get_class_table
from sfs_jax.optim import lr_schedule, make_optimizer, weight_decay_mask

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def paper():
    return config_lib.load_config_file(REPO / "configs" / "sfs_paper.py")


def test_sfs_paper_config_is_the_papers_recipe(paper):
    config_lib.check_keys(paper)
    t, d, m = paper.train, paper.data, paper.model
    # SGD momentum 0.9, lr 0.01, weight decay 5e-4, poly 0.9 over 50,000 its, 1,000 warm-up
    assert (t.lr, t.momentum, t.weight_decay, t.power) == (0.01, 0.9, 5e-4, 0.9)
    assert (t.steps, t.warmup) == (50_000, 1_000)
    # batch 12, random scale [0.5, 2.0], crop 640×640, horizontal flip p = 0.5
    assert d.batch_size == 12
    assert tuple(d.scale_range) == (0.5, 2.0) and tuple(d.crop) == (640, 640) and d.flip == 0.5
    # OHEM: p(true) < 0.7, at least valid/16 pixels; auxiliary losses on the auxiliary heads
    assert (t.loss, t.ohem_thresh, t.ohem_min_kept_div) == ("ohem", 0.7, 16)
    assert t.aux_weight > 0
    # BiSeNet (ResNet-18) + DCRM with the paper's S = 20, dynamic filter, ASN, at the output
    assert (m.name, m.backbone, m.width) == ("bisenet", "resnet18", 128)
    dcrm = m.dcrm
    assert dcrm.enabled and (dcrm.filter, dcrm.asn, dcrm.pool) == ("dynamic", True, 20)
    assert dcrm.placement == "output"
    # the 11 SFS classes in the paper's order, a user's folder dataset, float32
    assert d.source == "folder" and len(get_class_table(d.classes)) == 11
    assert list(get_class_table(d.classes).names[9:]) == ["Traversable curb",
                                                         "Non-traversable curb"]
    assert t.dtype == "float32" and t.head_lr_mult == 1.0
    assert m.ffm == "v1"


def test_sfs_paper_schedule_warmup_then_poly(paper):
    lr = lr_schedule(paper.train)
    assert float(lr(0)) == 0.0
    assert float(lr(500)) == pytest.approx(0.005)
    assert float(lr(1_000)) == pytest.approx(0.01)
    assert float(lr(25_500)) == pytest.approx(0.01 * 0.5 ** 0.9, rel=1e-6)
    assert float(lr(49_999)) == pytest.approx(0.01 * (1 / 49_000) ** 0.9, rel=1e-3)
    assert float(lr(50_000)) == 0.0


# Every convolution kernel of BiSeNet V1 (ResNet-18) + DCRM, written out from the architecture
# (not from the mask's rule): 20 in the backbone, 20 in BiSeNet's paths and heads, 2 in DCRM.
_BACKBONE = ["conv1"] + [f"layer{s}_{b}/conv{c}" for s in range(1, 5) for b in (0, 1)
                         for c in (1, 2)] + [f"layer{s}_0/downsample_conv" for s in (2, 3, 4)]
_BISENET = (
    [f"spatial_{i}/Conv_0" for i in range(3)] + ["spatial_out/Conv_0", "global_context/Conv_0"]
    + [f"arm{s}/{n}" for s in (16, 32) for n in ("conv/Conv_0", "att_conv")]
    + ["refine32/Conv_0", "refine16/Conv_0", "ffm/conv/Conv_0", "ffm/att_conv1", "ffm/att_conv2"]
    + [f"{h}/{n}" for h in ("head", "aux8", "aux16") for n in ("conv/Conv_0", "cls")])
DECAYED = ({f"net/backbone/{k}/kernel" for k in _BACKBONE}
           | {f"net/{k}/kernel" for k in _BISENET}
           | {"dcrm/gen_0/Conv_0/kernel", "dcrm/gen_out/kernel"})


@pytest.fixture(scope="module")
def bisenet_dcrm_params():
    model = models.create("bisenet", 11, dcrm={"pool": 20, "hidden": (32,)})
    shapes = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 64, 64, 3), jnp.uint8))
    rng = np.random.default_rng(0)
    return jax.tree.map(lambda s: jnp.asarray(rng.uniform(0.5, 1.5, s.shape), jnp.float32),
                        shapes["params"])


def _paths(tree) -> dict[str, object]:
    return {"/".join(str(k.key) for k in p): v
            for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def test_decayed_leaves_of_bisenet_dcrm_are_exactly_the_conv_kernels(bisenet_dcrm_params):
    assert len(_BACKBONE) == 20 and len(_BISENET) == 20 and len(DECAYED) == 42
    mask = _paths(weight_decay_mask(bisenet_dcrm_params))
    decayed = {k for k, v in mask.items() if v}
    assert decayed == DECAYED
    kept = set(mask) - decayed
    # Not decayed: every BatchNorm scale and bias, the classifier biases, DCRM's filter bias.
    assert all(k.endswith(("/scale", "/bias")) for k in kept)
    assert {"net/head/cls/bias", "net/aux8/cls/bias", "net/aux16/cls/bias",
            "dcrm/gen_out/bias", "net/backbone/bn1/scale", "net/ffm/conv/BatchNorm_0/bias"} <= kept
    assert len(kept) == len(mask) - 42


def test_optimizer_decays_exactly_those_leaves(bisenet_dcrm_params, paper):
    """A zero gradient at a step with lr > 0: the update is −lr·wd·p on the decayed leaves and
    exactly 0 elsewhere (momentum buffers start empty)."""
    tc = config_lib.apply_overrides(paper, {"train.warmup": 0}).train
    params = bisenet_dcrm_params
    tx = make_optimizer(tc, params)
    zeros = jax.tree.map(jnp.zeros_like, params)
    updates, _ = jax.jit(tx.update)(zeros, tx.init(params), params)
    got, values = _paths(updates), _paths(params)
    for key, u in got.items():
        u, p = np.asarray(u), np.asarray(values[key])
        if key in DECAYED:
            np.testing.assert_allclose(u, -0.01 * 5e-4 * p, rtol=1e-6, err_msg=key)
        else:
            assert not u.any(), key
