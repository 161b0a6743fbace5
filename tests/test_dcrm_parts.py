"""DCRM's shared and per-pixel filter parts switched off in turn (benchmarks/dcrm_parts.py)."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from _tiny_net import tiny_config
from test_dcrm import np_conv_bn_relu

from sfs_jax import data, evaluation, run
from sfs_jax.benchmarks import dcrm_parts
from sfs_jax.models.dcrm import pudf_pool
from sfs_jax.studies import stats

DCRM_ON = {"model.dcrm.enabled": True, "model.dcrm.hidden": (4,), "model.dcrm.pool": 4}


@pytest.fixture(scope="module")
def dcrm_workdir(tmp_path_factory):
    from sfs_jax.training import train

    workdir = tmp_path_factory.mktemp("parts") / "dcrm"
    train.run(tiny_config(**DCRM_ON), workdir)
    return workdir


def _val_images(config) -> np.ndarray:
    source = data.build_source(config.data, "val")
    return np.stack([source[i]["image"] for i in range(len(source))])


def test_the_parts_add_up_and_the_shared_one_is_the_mean_filter(dcrm_workdir):
    r = run.load_run(dcrm_workdir)
    host = jax.device_get(r.engine.get_state(r.state))
    rng = np.random.default_rng(0)  # both parts of order 1, not the near-zero trained filter
    head = {k: (0.3 * rng.standard_normal(v.shape)).astype(np.float32)
            for k, v in dcrm_parts.filter_head(host.params).items()}
    params = {**host.params, "dcrm": {**host.params["dcrm"], "gen_out": head}}
    x = _val_images(r.config)
    apply = jax.jit(lambda p: r.model.apply({"params": p, "batch_stats": host.batch_stats}, x,
                                            train=False))
    mean_h = dcrm_parts.mean_features(r, params, host.batch_stats, "val")
    out = {v: np.asarray(apply(dcrm_parts.version_params(params, v, mean_h)))
           for v in dcrm_parts.VERSIONS}
    z = out["none"]  # both parts off: the network's own scores (checked below)
    shared, per_pixel = out["shared_only"] - z, out["per_pixel_only"] - z
    assert np.abs(shared).max() > 1e-2 and np.abs(per_pixel).max() > 1e-2
    np.testing.assert_allclose(out["full"] - z, shared + per_pixel, atol=1e-4)

    # E[h] against a NumPy generator on the same scores; the shared part is the mean filter
    # W̄ = E[h]·K + b on the pooled scores, the same at every pixel.
    g = host.params["dcrm"]["gen_0"]
    h = np_conv_bn_relu(z, g["Conv_0"], g["BatchNorm_0"],
                        host.batch_stats["dcrm"]["gen_0"]["BatchNorm_0"])
    np.testing.assert_allclose(mean_h, h.mean(axis=(0, 1, 2)), rtol=1e-4, atol=1e-5)
    c = z.shape[-1]
    w_mean = (h.mean(axis=(0, 1, 2)) @ head["kernel"][0, 0] + head["bias"]).reshape(c, c)
    pooled = np.asarray(pudf_pool(z, 4, "bilinear"))
    want = np.einsum("ij,...j->...i", w_mean, pooled)
    np.testing.assert_allclose(shared, want - want.mean(-1, keepdims=True), atol=1e-4)

    vanilla = run.build_run(tiny_config(**{**DCRM_ON, "model.dcrm.enabled": False}))
    net_stats = {k: v for k, v in host.batch_stats.items() if k != "dcrm"}
    net_only = vanilla.model.apply({"params": {"net": params["net"]}, "batch_stats": net_stats},
                                   x, train=False)
    np.testing.assert_allclose(z, np.asarray(net_only), atol=1e-5)


def test_versions_are_written_for_paired_stats_kept_and_checked_on_rerun(
        dcrm_workdir, tmp_path, capsys, monkeypatch):
    out = tmp_path / "parts"
    args = ["--workdirs", str(dcrm_workdir), "--out", str(out), "--no-progress"]
    heads = []
    real = evaluation.evaluate_split

    def recording(engine, state, *a, **k):
        heads.append(jax.device_get(engine.get_state(state)).params["dcrm"]["gen_out"])
        return real(engine, state, *a, **k)

    monkeypatch.setattr(evaluation, "evaluate_split", recording)
    assert dcrm_parts.main(args) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert list(printed["runs"][0]["versions"]) == list(dcrm_parts.VERSIONS)

    r = run.load_run(dcrm_workdir)
    trained = jax.device_get(r.engine.get_state(r.state)).params["dcrm"]["gen_out"]
    full, shared, per_pixel, none = heads
    np.testing.assert_array_equal(full["kernel"], trained["kernel"])
    np.testing.assert_array_equal(full["bias"], trained["bias"])
    assert not np.any(shared["kernel"]) and np.any(shared["bias"])
    np.testing.assert_array_equal(per_pixel["kernel"], trained["kernel"])
    np.testing.assert_allclose(shared["bias"] + per_pixel["bias"], trained["bias"], atol=1e-7)
    assert not np.any(none["kernel"]) and not np.any(none["bias"])

    own, _ = real(r.engine, r.state, r.config, "val", list(r.class_table.names))
    recorded = json.loads((out / "full" / "seed=0" / "eval.json").read_text())
    assert recorded["confusion"] == own["confusion"]  # "full" is the run as trained
    assert "| seed 0 | per_pixel_only |" in (out / "dcrm_parts_val.md").read_text()
    names = list(r.class_table.names)
    t, n = names.index("Traversable curb"), names.index("Non-traversable curb")
    w_mean = np.asarray(shared["bias"]).reshape(len(names), len(names))
    contrast = printed["runs"][0]["curb_contrast"]
    magnitudes = [abs(v) for v in contrast.values()]
    assert magnitudes == sorted(magnitudes, reverse=True) and max(magnitudes) > 0
    for j, name in enumerate(names):
        assert contrast[name] == pytest.approx(w_mean[t, j] - w_mean[n, j], abs=1e-6)

    stats.main([str(out), "--baseline", "full"])
    paired = json.loads((out / "paired.json").read_text())
    assert set(paired["rows"]) == {"shared_only", "per_pixel_only", "none"}
    assert paired["rows"]["none"]["miou"]["n"] == 1

    heads.clear()
    assert dcrm_parts.main(args) == 0
    assert heads == []  # every version on record: nothing evaluated again
    with pytest.raises(ValueError, match=r"full/seed=0/eval.json holds split='val'"):
        dcrm_parts.main([*args, "--split", "test"])


def test_a_run_without_dynamic_dcrm_is_named_in_the_error():
    with pytest.raises(ValueError, match="runs/vanilla has no dynamic DCRM"):
        dcrm_parts.filter_head({"net": {}}, "runs/vanilla")
