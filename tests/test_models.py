"""Registry, SegmentationModel wrapper, BiSeNet / SwiftNet shapes and gradients, summary CLI."""

from __future__ import annotations

import json

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from _model_helpers import StandInNet, random_variables

from sfs_jax import config, models
from sfs_jax.models import DCRMConfig, SegmentationModel, create, create_from_config, register
from sfs_jax.models.dcrm import DCRM
from sfs_jax.models.layers import adaptive_avg_pool, conv, normalize_images, resize
from sfs_jax.models.summary import count_params, model_flops
from sfs_jax.models.swiftnet import spp_grids

C = 11


# ---------------------------------------------------------------- helpers
def shapes_of(model, h: int, w: int, batch: int = 1):
    x = jax.ShapeDtypeStruct((batch, h, w, 3), jnp.uint8)
    return jax.eval_shape(model.init, jax.random.key(0), x), x


def images(h: int, w: int, batch: int = 1, seed: int = 0) -> jax.Array:
    return jnp.asarray(np.random.default_rng(seed).integers(0, 256, (batch, h, w, 3), np.uint8))


class TinyNet(StandInNet):
    """A stride-4 stand-in network (cheap to compile) for testing the wrapper."""

    @nn.compact
    def __call__(self, x, train=False):
        y = conv(self.num_classes, 3, strides=4, use_bias=True, dtype=self.dtype)(x)
        return y, (conv(self.num_classes, 1, dtype=self.dtype)(y),)


@pytest.fixture
def tiny(monkeypatch):
    monkeypatch.setitem(models.MODELS, "tiny", TinyNet)
    return "tiny"


# ---------------------------------------------------------------- registry and config
def test_registry_has_the_networks_and_rejects_unknown_names():
    assert {"bisenet", "swiftnet"} <= set(models.MODELS)
    with pytest.raises(ValueError, match=r"unknown model 'unet'.*bisenet.*swiftnet"):
        create("unet", C)


def test_register_refuses_a_second_factory_under_one_name(monkeypatch):
    monkeypatch.setattr(models, "MODELS", {})  # register() reads the module global

    @register("x")
    def factory(**kw):
        return TinyNet(**kw)

    assert register("x")(factory) is factory  # re-registering the same factory is harmless
    with pytest.raises(ValueError, match="already registered"):
        register("x")(lambda **kw: TinyNet(**kw))


def test_create_from_base_config():
    cfg = config.base_config().model
    model = create_from_config(cfg, C)
    assert isinstance(model, SegmentationModel)
    assert model.net.__class__.__name__ == "BiSeNet"
    assert model.dcrm == DCRMConfig("dynamic", True, 20, "bilinear", (32,))
    assert model.placement == "output"
    with cfg.unlocked():
        cfg.name, cfg.dcrm.enabled, cfg.dcrm.placement = "swiftnet", False, "head"
    model = create_from_config(cfg, 5, dtype="bfloat16")
    assert model.dcrm is None and model.placement == "head" and model.dtype == jnp.bfloat16
    with cfg.unlocked():
        cfg.name = "nope"
    with pytest.raises(ValueError, match="unknown model 'nope'"):
        create_from_config(cfg, C)


@pytest.mark.parametrize("dcrm,match", [
    ({"filtr": "static"}, "unknown model.dcrm key.*filtr"),
    ({"filter": "median"}, "model.dcrm.filter"),
    ({"placement": "middle"}, "model.dcrm.placement"),
    ({"pool": 0}, "model.dcrm.pool"),
    ({"upsample": "cubic"}, "model.dcrm.upsample"),
    ({"hidden": (32, -1)}, "model.dcrm.hidden"),
])
def test_bad_dcrm_config_is_named(dcrm, match):
    with pytest.raises(ValueError, match=match):
        create("bisenet", C, dcrm=ml_collections.ConfigDict(dcrm))


# ---------------------------------------------------------------- wrapper semantics (tiny net)
@pytest.mark.parametrize("placement", ["output", "head"])
def test_placement_composes_dcrm_and_upsampling(tiny, placement):
    model = create(tiny, 4, dcrm={"pool": 3, "hidden": (6,), "placement": placement})
    shapes, _ = shapes_of(model, 22, 30)
    variables = random_variables(shapes, seed=1)
    x = images(22, 30, batch=2)
    got = jax.jit(model.apply)(variables, x)
    assert got.shape == (2, 22, 30, 4) and got.dtype == jnp.float32

    native = model.apply(variables, x, method=lambda m, x: m.net(normalize_images(x))[0])
    assert native.shape == (2, 6, 8, 4)
    dcrm = DCRM(4, pool=3, hidden=(6,))
    dvars = {"params": variables["params"]["dcrm"], "batch_stats": variables["batch_stats"]["dcrm"]}
    if placement == "output":
        want = dcrm.apply(dvars, resize(native, (22, 30)))
    else:
        want = resize(dcrm.apply(dvars, native), (22, 30))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
    assert np.abs(np.asarray(got) - np.asarray(resize(native, (22, 30)))).max() > 1e-2


def test_dcrm_model_equals_vanilla_at_init_and_train_mode_returns_aux(tiny):
    x = images(16, 24, batch=2)
    vanilla, refined = create(tiny, 3), create(tiny, 3, dcrm={"pool": 4})
    with jax.threefry_partitionable(False):  # faster to compile on CPU
        variables = jax.jit(refined.init)(jax.random.key(0), x)
    plain = {"params": {"net": variables["params"]["net"]}}
    np.testing.assert_array_equal(np.asarray(jax.jit(refined.apply)(variables, x)),
                                  np.asarray(jax.jit(vanilla.apply)(plain, x)))
    (logits, aux), _ = refined.apply(variables, x, train=True, mutable=["batch_stats"])
    assert logits.shape == (2, 16, 24, 3)
    assert len(aux) == 1 and aux[0].shape == (2, 16, 24, 3) and aux[0].dtype == jnp.float32


def test_bfloat16_model_returns_float32_logits(tiny):
    model = create(tiny, 3, dcrm={"pool": 4}, dtype=jnp.bfloat16)
    shapes, x = shapes_of(model, 16, 24)
    assert {leaf.dtype for leaf in jax.tree.leaves(shapes)} == {jnp.dtype(jnp.float32)}
    assert jax.eval_shape(model.apply, shapes, x).dtype == jnp.float32


# ---------------------------------------------------------------- BiSeNet / SwiftNet
NETS = {"bisenet": (8, 2), "swiftnet": (4, 0)}  # native stride, number of auxiliary heads


@pytest.mark.parametrize("name", sorted(NETS))
@pytest.mark.parametrize("h,w", [(250, 330), (640, 1280)])
def test_output_shapes_by_eval_shape(name, h, w):
    stride, n_aux = NETS[name]
    shapes, x = shapes_of(create(name, C, dcrm={}), h, w)
    assert set(shapes["params"]) == {"net", "dcrm"}
    vanilla = {k: {"net": v["net"]} for k, v in shapes.items()}  # the same net without DCRM
    for dcrm, variables in [(None, vanilla), ({"placement": "output"}, shapes),
                            ({"placement": "head"}, shapes)]:
        model = create(name, C, dcrm=dcrm)
        assert jax.eval_shape(model.apply, variables, x).shape == (1, h, w, C)
    (logits, aux), _ = jax.eval_shape(
        lambda v, x: model.apply(v, x, train=True, mutable=["batch_stats"]), shapes, x)
    assert logits.shape == (1, h, w, C)
    assert [a.shape for a in aux] == [(1, h, w, C)] * n_aux
    native = jax.eval_shape(lambda v, x: model.apply(v, x, method=lambda m, x: m.net(x)[0]),
                            shapes, x)
    assert native.shape == (1, -(-h // stride), -(-w // stride), C)


@pytest.mark.parametrize("name,placement", [("bisenet", "output"), ("swiftnet", "head")])
def test_runs_at_250x330_and_every_parameter_gets_a_gradient(name, placement):
    # One compiled train-mode forward + backward at a size the strides do not divide.
    # DCRM's last layer starts at zero; then dT/dh = 0 and the generator's other weights would
    # (correctly) get no gradient. random_variables() makes it non-zero, so a zero gradient
    # anywhere means a parameter is disconnected. Batch 3: BatchNorm over a 1×1 pooled map (ARM,
    # global context) of batch 2 normalises to ±1 whatever its input, starving what feeds it.
    h, w = 250, 330
    model = create(name, C, dcrm={"placement": placement})
    shapes, _ = shapes_of(model, h, w, batch=3)
    variables = random_variables(shapes, seed=2)
    x = images(h, w, batch=3, seed=3)
    target = jnp.asarray(np.random.default_rng(4).standard_normal((3, h, w, C)), jnp.float32)

    def loss(params):
        (logits, aux), updates = model.apply(
            {"params": params, "batch_stats": variables["batch_stats"]}, x, train=True,
            mutable=["batch_stats"])
        return sum(jnp.mean(a * target) for a in (logits, *aux)), (logits, aux, updates)

    grads, (logits, aux, updates) = jax.jit(jax.grad(loss, has_aux=True))(variables["params"])
    assert logits.shape == (3, h, w, C) and logits.dtype == jnp.float32
    assert [a.shape for a in aux] == [(3, h, w, C)] * NETS[name][1]
    assert all(np.isfinite(np.asarray(a)).all() for a in (logits, *aux))
    assert set(updates["batch_stats"]) == set(shapes["batch_stats"])
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    dead = [jax.tree_util.keystr(p) for p, g in flat if not np.abs(np.asarray(g)).max() > 0]
    assert not dead, dead
    assert len(flat) == len(jax.tree.leaves(shapes["params"]))


def test_adaptive_avg_pool_matches_pytorch_bins():
    rng = np.random.default_rng(5)
    x = rng.standard_normal((2, 7, 10, 3)).astype(np.float32)
    for grid in [(8, 11), (4, 6), (2, 3), (3, 4), (1, 1)]:
        want = np.empty((2, *grid, 3), np.float32)
        for i in range(grid[0]):
            for j in range(grid[1]):
                r0, r1 = (i * 7) // grid[0], -(-((i + 1) * 7) // grid[0])
                c0, c1 = (j * 10) // grid[1], -(-((j + 1) * 10) // grid[1])
                want[:, i, j] = x[:, r0:r1, c0:c1].mean(axis=(1, 2))
        np.testing.assert_allclose(np.asarray(adaptive_avg_pool(jnp.asarray(x), grid)), want,
                                   rtol=1e-5, atol=1e-6)


def test_spp_grids_keep_aspect_ratio():
    assert spp_grids(20, 40) == ((8, 16), (4, 8), (2, 4))  # 640×1280 input
    assert spp_grids(8, 11) == ((8, 11), (4, 6), (2, 3))  # 250×330 input: round(5.5) = 6
    assert spp_grids(2, 1) == ((8, 4), (4, 2), (2, 1))


# ---------------------------------------------------------------- summary
def test_count_params_and_flops(tiny):
    vanilla, refined = create(tiny, 3), create(tiny, 3, dcrm={"pool": 4, "hidden": (5,)})
    v_shapes, x = shapes_of(vanilla, 16, 24)
    r_shapes, _ = shapes_of(refined, 16, 24)
    # net: 3×3×3×3 kernel + 3 bias, 1×1×3×3 aux; DCRM: 3×3×3×5 + BN 2·5 + 1×1×5×9 + 9 bias.
    assert count_params(v_shapes) == 81 + 3 + 9
    assert count_params(r_shapes) - count_params(v_shapes) == 135 + 10 + 45 + 9
    f0, f1 = model_flops(vanilla, v_shapes, x.shape), model_flops(refined, r_shapes, x.shape)
    # The dynamic filter's 1×1 conv alone is 2·5·9 FLOPs per pixel.
    assert f1 - f0 > 2 * 5 * 9 * 16 * 24


def test_summary_cli_prints_table_and_json(tiny, capsys):
    from sfs_jax.models.__main__ import main

    assert main(["--summary", "--models", tiny, "--height", "16", "--width", "24",
                 "--num-classes", "3"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert any(line.startswith("tiny") for line in out)
    report = json.loads(out[-1])
    row = report["models"][0]
    assert report["height"] == 16 and row["model"] == "tiny"
    assert row["params_dcrm"] > row["params"] and 0 < row["dcrm_flop_share"] < 1
    assert row["dcrm_output"]["filter_bytes"] == 16 * 24 * 9 * 4
    assert row["dcrm_head"]["shape"] == [1, 4, 6, 3]
    with pytest.raises(SystemExit):
        main(["--summary", "--models", "nope"])
