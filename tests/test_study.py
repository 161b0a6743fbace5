"""The DCRM study's tools: the unbounded synthetic stream, the static-convolution row,
seed pairing across Table 2's rows, the paired t-interval, the probe, and the two measurements."""

import math

import _tiny_net  # noqa: F401  (registers tiny_bn)
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfs_jax import config as config_lib
from sfs_jax import data, models, run
from sfs_jax.benchmarks import context_probe, synthetic_stats
from sfs_jax.data.synthetic import SyntheticStream, render_scene, stream_index
from sfs_jax.models.dcrm import DCRM, DCRMConfig, parse_dcrm
from sfs_jax.studies import stats

SIZE = (32, 48)
STREAM = {"data.source": "synthetic_stream", "data.synthetic_size": SIZE, "data.crop": SIZE,
          "data.synthetic_count": 3, "data.batch_size": 2}


def _cfg(**overrides):
    return config_lib.apply_overrides(config_lib.base_config(), {**STREAM, **overrides})


# ----------------------------------------------------------------------------- the stream


def test_stream_scene_is_a_function_of_seed_and_index():
    a, b = SyntheticStream(SIZE, seed=0), SyntheticStream(SIZE, seed=0)
    k = stream_index(3, 5)
    np.testing.assert_array_equal(a[k]["image"], b[k]["image"])
    np.testing.assert_array_equal(a[k]["image"], render_scene(0, k, SIZE)["image"])
    assert stream_index(3, 5) != stream_index(4, 5) != stream_index(3, 6)
    assert (a[stream_index(4, 5)]["image"] != a[k]["image"]).mean() > 0.5


def test_stream_batches_identical_whatever_the_worker_count():
    cfg = _cfg(**{"data.scale_range": (1.0, 1.0), "data.flip": 0.0})
    plain = list(data.make_train_loader(cfg.data, 7, num_steps=3))
    for b in plain:
        assert b["image"].shape == (2, *SIZE, 3)
    workers = config_lib.apply_overrides(cfg, {"data.num_workers": 2})
    threaded = list(data.make_train_loader(workers.data, 7, num_steps=3))
    for x, y in zip(plain, threaded, strict=True):
        np.testing.assert_array_equal(x["image"], y["image"])
        np.testing.assert_array_equal(x["label"], y["label"])
    # Batch n, row j is scene stream_index(seed, n·B + j), never an epoch permutation.
    np.testing.assert_array_equal(plain[2]["label"][1],
                                  render_scene(0, stream_index(7, 5), SIZE)["label"])
    other_seed = list(data.make_train_loader(cfg.data, 8, num_steps=1))
    assert (other_seed[0]["image"] != plain[0]["image"]).mean() > 0.5


def test_stream_loader_resumes_and_reports_unbounded_state():
    cfg = _cfg()
    loader = data.make_train_loader(cfg.data, 1, num_steps=3)
    first = [next(loader) for _ in range(2)]
    state = loader.get_state()
    assert state["num_records"] == 0 and state["step"] == 2
    again = data.make_train_loader(cfg.data, 1, num_steps=3)
    again.set_state({**state, "step": 1})
    np.testing.assert_array_equal(next(again)["image"], first[1]["image"])


def test_stream_val_and_test_are_fixed_sets():
    cfg = _cfg()
    for split in ("val", "test"):
        a, b = data.build_source(cfg.data, split), data.build_source(cfg.data, split)
        assert len(a) == 3
        for i in range(3):
            np.testing.assert_array_equal(a[i]["image"], b[i]["image"])
    # independent of the training seed, and val != test
    other = _cfg(seed=5)
    np.testing.assert_array_equal(data.build_source(other.data, "val")[0]["label"],
                                  data.build_source(cfg.data, "val")[0]["label"])
    assert (data.build_source(cfg.data, "val")[0]["image"]
            != data.build_source(cfg.data, "test")[0]["image"]).mean() > 0.5


# ----------------------------------------------------------------------------- static conv row


def test_conv_filter_shapes_identity_at_init_and_no_pooling():
    z = jax.random.normal(jax.random.key(0), (2, 12, 16, 11))
    module = DCRM(11, filter="conv", conv_kernel=5)
    variables = module.init(jax.random.key(1), z)
    kernel = variables["params"]["conv_filter"]["kernel"]
    assert kernel.shape == (5, 5, 11, 11)
    assert set(variables["params"]) == {"conv_filter"}
    np.testing.assert_array_equal(module.apply(variables, z), z)
    # a non-zero kernel: the adjustment sums to zero over classes (ASN kept), shape preserved
    bumped = jax.tree_util.tree_map(lambda x: x + 0.1, variables)
    out = module.apply(bumped, z)
    assert out.shape == z.shape
    np.testing.assert_allclose(jnp.sum(out - z, -1), 0.0, atol=1e-4)
    # 'conv' reaches k//2 pixels only: a far-away change leaves a pixel untouched
    far = z.at[:, 0, 0].add(5.0)
    np.testing.assert_allclose(module.apply(bumped, far)[:, 10, 14], out[:, 10, 14], atol=1e-6)


def test_conv_filter_config_and_model():
    cfg, _ = parse_dcrm({"enabled": True, "filter": "conv", "conv_kernel": 3})
    assert cfg == DCRMConfig(filter="conv", conv_kernel=3)
    with pytest.raises(ValueError, match="conv_kernel"):
        DCRMConfig(filter="conv", conv_kernel=0)
    c = _cfg(**{"model.dcrm.filter": "conv", "model.dcrm.conv_kernel": 3,
                "model.width": 16})
    m = models.create_from_config(c.model, 11)
    x = jnp.zeros((1, *SIZE, 3), jnp.uint8)
    v = jax.eval_shape(m.init, jax.random.key(0), x)  # shapes only: no compile
    assert v["params"]["dcrm"]["conv_filter"]["kernel"].shape == (3, 3, 11, 11)


# ----------------------------------------------------------------------------- seed pairing

ROWS = {
    "vanilla": {"model.dcrm.enabled": False},
    "DCRM": {"model.dcrm.enabled": True},
    "conv": {"model.dcrm.filter": "conv"},
    "no ASN": {"model.dcrm.asn": False},
    "pooled": {"model.dcrm.filter": "static"},
}


def test_rows_share_initial_backbone_and_data_order_for_a_seed():
    leaves, batches = {}, {}
    for name, row in ROWS.items():
        # A net with BatchNorm and an auxiliary head standing in for BiSeNet: what pairs the
        # rows is the wrapper's naming of the net's parameters, whatever the net.
        c = _cfg(seed=3, **{"model.name": "tiny_bn", "model.dcrm.hidden": (4,), **row})
        r = run.build_run(c)
        params = jax.device_get(r.state.params)
        leaves[name] = {jax.tree_util.keystr(k): np.asarray(v) for k, v in
                        jax.tree_util.tree_leaves_with_path(params["net"])}
        batches[name] = next(data.make_train_loader(c.data, c.seed, num_steps=1))
    ref = leaves["vanilla"]
    for name in ROWS:
        assert leaves[name].keys() == ref.keys(), name
        for key, value in ref.items():
            np.testing.assert_array_equal(leaves[name][key], value, err_msg=f"{name} {key}")
        np.testing.assert_array_equal(batches[name]["image"], batches["vanilla"]["image"])
    other = run.build_run(_cfg(seed=4, **{"model.name": "tiny_bn", "model.dcrm.enabled": False}))
    some = sorted(ref)[0]
    other_leaf = jax.device_get(other.state.params)
    other_leaves = {jax.tree_util.keystr(k): np.asarray(v) for k, v in
                    jax.tree_util.tree_leaves_with_path(other_leaf["net"])}
    assert not all(np.array_equal(other_leaves[k], ref[k]) for k in (some, *sorted(ref)[1:5]))


# ----------------------------------------------------------------------------- paired CI


def test_t_interval_against_a_hand_computed_case():
    # d = 1, 2, 3, 4, 5: mean 3, sd sqrt(2.5) = 1.5811, t(4, 0.975) = 2.7764
    # half = 2.7764 * 1.5811 / sqrt(5) = 1.9632
    out = stats.t_interval([1, 2, 3, 4, 5])
    assert out["n"] == 5 and out["mean"] == 3.0
    assert math.isclose(out["sd"], math.sqrt(2.5))
    assert math.isclose(out["t"], 2.7764451, rel_tol=1e-6)
    assert math.isclose(out["lo"], 3 - 1.9632, abs_tol=1e-3)
    assert math.isclose(out["hi"], 3 + 1.9632, abs_tol=1e-3)
    assert stats.t_interval([2.0])["lo"] is None


def test_paired_differences_pair_by_seed(tmp_path):
    def ev(m, t):
        return {"miou": m, "iou": {"Traversable curb": t, "Non-traversable curb": float("nan")}}

    rows = {"vanilla": {0: ev(0.50, 0.10), 1: ev(0.60, 0.20), 2: ev(0.55, 0.30)},
            "DCRM": {0: ev(0.52, 0.15), 1: ev(0.61, 0.22), 3: ev(0.9, 0.9)}}
    out = stats.paired_differences(rows, "vanilla")
    miou = out["rows"]["DCRM"]["miou"]
    assert miou["n"] == 2  # seeds 0 and 1 only
    assert np.allclose(list(miou["per_seed"].values()), [2.0, 1.0])
    assert out["rows"]["DCRM"]["Non-traversable curb"]["n"] == 0
    assert "DCRM" in stats.to_markdown(out)
    assert stats.plot_paired(out, tmp_path / "p.png").is_file()
    with pytest.raises(ValueError, match="baseline"):
        stats.paired_differences(rows, "nope")


def test_curb_confusion_share_from_the_confusion_matrix():
    names = ["Sidewalk", "Traversable curb", "Non-traversable curb"]
    # true traversable curb: 6 right, 3 taken for non-traversable, 1 for sidewalk
    cm = [[5, 0, 0], [1, 6, 3], [0, 2, 8]]
    ev = {"miou": 0.5, "iou": dict.fromkeys(names, 0.5), "confusion": cm}
    assert stats.metric_value(ev, "Traversable curb→Non-traversable curb") == pytest.approx(0.3)
    assert stats.metric_value(ev, "Non-traversable curb→Traversable curb") == pytest.approx(0.2)
    assert stats.metric_value({"miou": 0.5, "iou": ev["iou"]}, "Sidewalk→Sidewalk") is None
    ev2 = {**ev, "confusion": [[5, 0, 0], [1, 8, 1], [0, 2, 8]]}
    out = stats.paired_differences({"a": {0: ev}, "b": {0: ev2}}, "a")
    assert out["rows"]["b"]["Traversable curb→Non-traversable curb"]["per_seed"] == {
        0: pytest.approx(-20.0)}


# ----------------------------------------------------------------------------- the probe


PROBE_BASE = {"model.name": "tiny_bn", "data.synthetic_count": 2, "train.steps": 1,
              "train.warmup": 0, "train.log_every": 1, "train.eval_every": 1,
              "train.checkpoint_every": 1, "train.progress": False, "eval.num_images": 1,
              "eval.num_vis": 0}


@pytest.fixture(scope="module")
def vanilla_workdir(tmp_path_factory):
    from sfs_jax.training import train

    workdir = tmp_path_factory.mktemp("probe") / "vanilla"
    train.run(_cfg(**PROBE_BASE, **{"model.dcrm.enabled": False}), workdir)
    return workdir


def test_probe_trains_only_dcrm_from_a_trained_workdir(vanilla_workdir):
    base = PROBE_BASE
    trained = jax.device_get(run.load_run(vanilla_workdir).state)

    probe = _cfg(**base, **{"model.dcrm.hidden": (4,), "model.init_from": str(vanilla_workdir),
                            "train.trainable": "dcrm", "train.aux_weight": 0.0})
    r = run.build_run(probe)
    start = jax.device_get(r.state)
    for part in ("params", "batch_stats"):
        jax.tree_util.tree_map(np.testing.assert_array_equal, getattr(start, part)["net"],
                               getattr(trained, part)["net"])
    batch = next(data.make_train_loader(probe.data, probe.seed, num_steps=1))
    state, _ = r.engine.train_step(r.state, r.engine.put_batch(batch), jax.random.key(0))
    after = jax.device_get(state)
    for part in ("params", "batch_stats"):  # the frozen net: not a bit moved, BN stats included
        jax.tree_util.tree_map(np.testing.assert_array_equal, getattr(after, part)["net"],
                               getattr(trained, part)["net"])
    moved = jax.tree_util.tree_map(lambda a, b: bool(np.any(a != b)), after.params["dcrm"],
                                   start.params["dcrm"])
    assert any(jax.tree_util.tree_leaves(moved))
    with pytest.raises(ValueError, match="dcrm"):
        run.build_run(_cfg(**base, **{"model.dcrm.enabled": False, "train.trainable": "dcrm"}))


def test_cached_probe_writes_paired_evals(vanilla_workdir, tmp_path, capsys):
    import json

    from sfs_jax.benchmarks import dcrm_probe

    out = tmp_path / "probe"
    dcrm_probe.main(["--workdir", str(vanilla_workdir), "--out", str(out), "--seeds", "0",
                     "--variants", "DCRM", "conv", "--train-scenes", "2", "--val-scenes", "1",
                     "--steps", "2", "--batch", "1", "--crop", "16x24"])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [r["variant"] for r in summary["runs"]] == ["DCRM", "conv"]
    before = json.loads((out / "before" / "eval.json").read_text())
    assert before["num_images"] == 1 and "Traversable curb" in before["iou"]
    stats.main([str(out), "--baseline", "before", "--baseline-eval",
                str(out / "before" / "eval.json")])
    paired = json.loads((out / "paired.json").read_text())
    assert set(paired["rows"]) == {"DCRM", "conv"}
    assert paired["rows"]["DCRM"]["miou"]["n"] == 1
    stats.main([str(out), "--baseline", "conv", "--name", "paired_vs_conv"])
    vs_conv = json.loads((out / "paired_vs_conv.json").read_text())
    assert vs_conv["baseline"] == "conv" and set(vs_conv["rows"]) == {"DCRM"}
    assert (out / "paired_vs_conv.md").is_file() and (out / "paired_vs_conv.png").is_file()
    assert json.loads((out / "paired.json").read_text()) == paired  # not overwritten


# ----------------------------------------------------------------------------- measurements


def test_vertical_runs_and_stats():
    mask = np.zeros((6, 3), bool)
    mask[1:3, 0] = True
    mask[4:6, 0] = True
    mask[0:5, 2] = True
    assert sorted(synthetic_stats.vertical_runs(mask).tolist()) == [2, 2, 5]
    assert synthetic_stats.pixel_weighted(np.array([1, 3]))["pixel_median"] == 3
    out, _ = synthetic_stats.size_stats(SIZE, 2)
    assert 0 < out["non_traversable_curb"]["pixel_share"] < 1


def test_context_probe_logistic_fit_and_braille_feature():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 2))
    y = (x[:, 0] > 0).astype(float)
    w = context_probe.fit_logistic(x, y)
    assert context_probe.accuracy(w, x, y) > 0.95
    samples = context_probe.sample_pixels(SIZE, 3, "val", per_class=5)
    xb, yb = context_probe.features(samples, 3, radius=4.0)
    assert xb.shape[1] == 3 * 3 * 3 + 1 and len(xb) == len(yb) > 0


def test_asn_changes_neither_the_loss_nor_the_prediction():
    """σ(T) = T − mean_c T shifts every class score of a pixel by the same amount: softmax, the
    (OHEM) cross-entropy and argmax are all blind to it, so DCRM and DCRM without ASN train and
    predict identically (the probe found them equal to the last digit; this is why)."""
    from sfs_jax import losses
    from sfs_jax.models.dcrm import asn

    z = jax.random.normal(jax.random.key(0), (2, 8, 8, 11)) * 3
    t = jax.random.normal(jax.random.key(1), (2, 8, 8, 11)) * 5
    y = jax.random.randint(jax.random.key(2), (2, 8, 8), 0, 11)
    for fn in (losses.cross_entropy, losses.ohem_cross_entropy):
        a, b = fn(z + t, y), fn(z + asn(t), y)
        np.testing.assert_allclose(a, b, rtol=1e-5)
    np.testing.assert_array_equal(jnp.argmax(z + t, -1), jnp.argmax(z + asn(t), -1))
