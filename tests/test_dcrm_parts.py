"""DCRM's dynamic and static filter parts switched off in turn (benchmarks/dcrm_parts.py)."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from _tiny_net import tiny_config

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


def _val_images(config, n: int = 2) -> np.ndarray:
    source = data.build_source(config.data, "val")
    return np.stack([source[i]["image"] for i in range(n)])


def test_the_parts_add_up_to_the_whole_adjustment(dcrm_workdir):
    r = run.load_run(dcrm_workdir)
    params = jax.device_get(r.state.params)
    rng = np.random.default_rng(0)  # both parts of order 1, not the near-zero trained filter
    head = {k: (0.3 * rng.standard_normal(v.shape)).astype(np.float32)
            for k, v in dcrm_parts.filter_head(params).items()}
    params = {**params, "dcrm": {**params["dcrm"], "gen_out": head}}
    x = _val_images(r.config)
    apply = jax.jit(lambda p: r.model.apply({"params": p, "batch_stats": r.state.batch_stats}, x,
                                            train=False))
    out = {v: np.asarray(apply(dcrm_parts.version_params(params, *keep)))
           for v, keep in dcrm_parts.VERSIONS.items()}
    none = out["none"]
    static, dynamic = out["static_only"] - none, out["dynamic_only"] - none
    assert np.abs(static).max() > 1e-2 and np.abs(dynamic).max() > 1e-2
    np.testing.assert_allclose(out["full"] - none, static + dynamic, atol=1e-4)

    # The static part is the one C×C matrix (the bias) on the pooled scores, at every pixel.
    c = none.shape[-1]
    pooled = np.asarray(pudf_pool(none, 4, "bilinear"))
    shared = np.einsum("ij,...j->...i", head["bias"].reshape(c, c), pooled)
    np.testing.assert_allclose(static, shared - shared.mean(-1, keepdims=True), atol=1e-4)

    # With both parts off, the scores are the network's own, before DCRM.
    vanilla = run.build_run(tiny_config(**{**DCRM_ON, "model.dcrm.enabled": False}))
    net_stats = {k: v for k, v in r.state.batch_stats.items() if k != "dcrm"}
    net_only = vanilla.model.apply({"params": {"net": params["net"]}, "batch_stats": net_stats},
                                   x, train=False)
    np.testing.assert_allclose(none, np.asarray(net_only), atol=1e-5)


def test_versions_are_written_for_paired_stats_and_kept_on_rerun(dcrm_workdir, tmp_path,
                                                                 capsys, monkeypatch):
    out = tmp_path / "parts"
    args = ["--workdirs", str(dcrm_workdir), "--out", str(out), "--no-progress"]
    assert dcrm_parts.main(args) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert list(printed["runs"][0]["versions"]) == list(dcrm_parts.VERSIONS)
    full = json.loads((out / "full" / "seed=0" / "eval.json").read_text())

    r = run.load_run(dcrm_workdir)  # "full" is the run as trained
    own, _ = evaluation.evaluate_split(r.engine, r.state, r.config, "val",
                                       list(r.class_table.names))
    assert full["confusion"] == own["confusion"]
    assert "| seed 0 | dynamic_only |" in (out / "dcrm_parts_val.md").read_text()
    names = list(r.class_table.names)
    bias = np.asarray(jax.device_get(r.state.params)["dcrm"]["gen_out"]["bias"])
    bias = bias.reshape(len(names), len(names))
    t, n = names.index("Traversable curb"), names.index("Non-traversable curb")
    contrast = printed["runs"][0]["curb_contrast"]
    magnitudes = [abs(v) for v in contrast.values()]
    assert magnitudes == sorted(magnitudes, reverse=True) and max(magnitudes) > 0
    for j, name in enumerate(names):
        assert contrast[name] == pytest.approx(bias[t, j] - bias[n, j], abs=1e-7)

    stats.main([str(out), "--baseline", "full"])
    paired = json.loads((out / "paired.json").read_text())
    assert set(paired["rows"]) == {"static_only", "dynamic_only", "none"}
    assert paired["rows"]["none"]["miou"]["n"] == 1

    def refuse(*a, **k):
        raise AssertionError("a finished version was evaluated again")

    monkeypatch.setattr(evaluation, "evaluate_split", refuse)
    assert dcrm_parts.main(args) == 0  # every version on file: nothing re-evaluated


def test_a_run_without_dynamic_dcrm_is_named_in_the_error():
    with pytest.raises(ValueError, match="runs/vanilla has no dynamic DCRM"):
        dcrm_parts.filter_head({"net": {}}, "runs/vanilla")
