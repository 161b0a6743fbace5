"""Deployment artefacts at an odd size (45×61): ONNX (onnxruntime) and jax.export (loaded by a
process without the model code) agree with the JAX model; the rewrites behind the ONNX path are
exact; the files the CLI writes agree with the trained model, also at 640×1280 (slow); bad
artefacts are named."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest
from _fixtures import SIZE, scenes, tiny_predictor, tiny_workdir
from jax import lax

from sfs_jax.deploy import artifact, onnx
from sfs_jax.deploy import export as ex
from sfs_jax.deploy.predictor import Predictor
from sfs_jax.models import dcrm_tiled

H, W = 45, 61


def _sharp_variables(p):
    """The tiny model's variables with a non-identity DCRM and a confident head."""
    rng = np.random.default_rng(0)

    def change(path, x):
        key = jax.tree_util.keystr(path)
        x = np.asarray(x)
        if "gen_out" in key:
            return (0.2 * rng.standard_normal(x.shape)).astype(x.dtype)
        if "['head']['cls']" in key:
            return 30.0 * x
        return x

    return jax.tree_util.tree_map_with_path(change, jax.device_get(p.variables))


@pytest.fixture(scope="module")
def sharpened():
    """The tiny model with a non-identity DCRM and a confident head, so that the export is
    compared on a working refinement path and on scores far from uniform."""
    p = tiny_predictor()
    variables = _sharp_variables(p)
    fn = artifact.inference_function(p.model, variables)
    images = scenes(2, size=(H, W))[0]
    reference = jax.device_get(jax.jit(fn)(images[:1]))
    return p, fn, images, reference


@pytest.fixture(scope="module")
def stablehlo_file(sharpened, tmp_path_factory):
    p, fn, _, _ = sharpened
    spec = artifact.input_spec(H, W, batch=None)  # any batch size
    path = tmp_path_factory.mktemp("export") / "model.jaxexport"
    return artifact.export_stablehlo(fn, spec, path, artifact.sidecar(spec.shape, p.class_table,
                                                          fmt="jax.export"))


def assert_agree(reference, other, score_tol=1e-4):
    got = onnx.agreement(reference, other)
    assert got["same_ids"] >= 0.999, got
    assert got["max_score_diff"] < score_tol, got


def test_reference_is_not_trivial(sharpened):
    _, _, _, (scores, ids) = sharpened
    assert scores.shape == (1, H, W, 11) and ids.shape == (1, H, W) and ids.dtype == np.int32
    assert scores.max() > 0.9 and len(np.unique(ids)) > 1  # peaked scores, several classes


@pytest.mark.parametrize("shape, window, strides, padding", [
    ((1, 9, 11, 3), (1, 3, 3, 1), (1, 2, 2, 1), ((0, 0), (1, 1), (1, 1), (0, 0))),  # ResNet stem
    ((1, 45, 61, 4), (1, 20, 20, 1), (1, 20, 20, 1), ((0, 0), (0, 15), (0, 19), (0, 0))),  # DCRM
    ((2, 6, 5, 2), (1, 2, 3, 1), (1, 1, 2, 1), ((0, 0), (0, 0), (2, 1), (0, 0))),
])
def test_max_pool_rewrite_is_exact(shape, window, strides, padding):
    x = np.random.default_rng(1).standard_normal(shape).astype(np.float32)
    ref = lax.reduce_window(x, -np.inf, lax.max, window, strides, padding)
    got = onnx.max_pool_by_slices(x, window_dimensions=window, window_strides=strides,
                                padding=padding)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))


def test_simplified_graph_folds_constants_and_has_no_window_max(sharpened):
    p, fn, images, reference = sharpened
    spec = artifact.input_spec(H, W, 1)
    with dcrm_tiled.untiled():  # as the exporter traces: DCRM's plain form, reduce-window pool
        plain = jax.make_jaxpr(fn)(spec)
        simple = jax.make_jaxpr(onnx.simplified(fn, spec))(spec)

    def prims(closed):
        return [e.primitive.name for e in closed.jaxpr.eqns]

    assert "reduce_window_max" in prims(plain) and "rsqrt" in prims(plain)
    assert "reduce_window_max" not in prims(simple)
    assert "rsqrt" not in prims(simple)  # BatchNorm folded to a per-channel affine map
    assert len(simple.jaxpr.eqns) < len(plain.jaxpr.eqns)


def test_onnx_matches_jax_in_onnxruntime(sharpened, tmp_path):
    pytest.importorskip("jax2onnx")
    pytest.importorskip("onnxruntime")
    p, fn, images, reference = sharpened
    spec = artifact.input_spec(H, W, 1)
    path = onnx.export_onnx(fn, spec, tmp_path / "model.onnx",
                          artifact.sidecar(spec.shape, p.class_table, fmt="onnx"))
    runner = onnx.OnnxRunner(path)
    assert runner.class_table.names == p.class_table.names
    assert_agree(reference, runner(images[:1]))
    meta = json.loads(artifact.sidecar_path(path).read_text())
    assert meta["input_shape"] == [1, H, W, 3] and meta["color"] == "rgb"
    # the operators DCRM needs are there (conv, pooling as ReduceMax, resize as einsum, mean)
    assert {"Conv", "ReduceMax", "Einsum"} <= set(meta["onnx_operators"])


def test_stablehlo_loads_without_the_model_code(sharpened, stablehlo_file, tmp_path):
    _, _, images, reference = sharpened
    np.save(tmp_path / "images.npy", images)
    script = textwrap.dedent(f"""
        import json, sys
        import numpy as np
        from jax import export
        exported = export.deserialize(bytearray(open({str(stablehlo_file)!r}, "rb").read()))
        meta = json.load(open({str(stablehlo_file) + ".json"!r}))
        scores, ids = exported.call(np.load({str(tmp_path / "images.npy")!r}))
        np.savez({str(tmp_path / "out.npz")!r}, scores=np.asarray(scores), ids=np.asarray(ids))
        assert not any(m.startswith("sfs_jax") for m in sys.modules), "model code was imported"
        print(len(meta["classes"]["classes"]))
    """)
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    done = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().splitlines()[-1] == "11"
    out = np.load(tmp_path / "out.npz")
    assert out["ids"].shape == (2, H, W)  # batch-polymorphic module, called with 2 images
    assert_agree(reference, (out["scores"][:1], out["ids"][:1]))


def test_predictor_from_export(sharpened, stablehlo_file):
    _, _, images, reference = sharpened
    q = Predictor.from_export(stablehlo_file)
    assert q.class_table.names == tiny_predictor().class_table.names
    ids, scores = q.predict(images[0], return_scores=True)
    assert ids.shape == (H, W)
    assert_agree(reference, (scores[None], ids[None]))


def test_cli_exports_both_formats(tmp_path, capsys):
    pytest.importorskip("jax2onnx")
    code = ex.main(["--workdir", str(tiny_workdir()), "--height", str(H), "--width", str(W),
                    "--out", str(tmp_path)])
    assert code == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["onnx"] == str(tmp_path / f"model_{H}x{W}.onnx")
    assert report["stablehlo"] == str(tmp_path / f"model_{H}x{W}.jaxexport")
    meta = json.loads((tmp_path / f"model_{H}x{W}.jaxexport.json").read_text())
    assert meta["source"]["checkpoint"] == "best" and meta["model"]["name"] == "bisenet"
    assert meta["source"]["step"] == 2 and meta["classes"]["name"] == "sfs"
    images = scenes(1, size=(H, W))[0]
    scores, ids = onnx.OnnxRunner(report["onnx"])(images)
    assert scores.shape == (1, H, W, 11) and ids.shape == (1, H, W)
    np.testing.assert_allclose(scores.sum(-1), 1.0, atol=1e-5)
    # Both files the CLI wrote, run back against the trained model applied directly.
    reference = _direct_reference(images)
    assert_same_as_model(reference, scores, ids)
    exported, _ = artifact.load_stablehlo(report["stablehlo"])
    assert_same_as_model(reference, *map(np.asarray, jax.device_get(exported.call(images))))


def _direct_reference(images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """softmax / argmax of the tiny run's model applied directly (not ``inference_function``)."""
    p = tiny_predictor()
    logits = jax.jit(lambda v, x: p.model.apply(v, x, train=False))(p.variables, images)
    scores = np.asarray(jax.nn.softmax(logits, axis=-1))
    return scores, scores.argmax(-1)


def assert_same_as_model(reference, scores, ids, score_tol: float = 1e-5) -> None:
    """Scores everywhere; ids where the reference's two best scores are ≥ 1e-4 apart (the tiny
    run's scores are nearly uniform after two steps, and a near-tie may flip on reassociation)."""
    ref_scores, ref_ids = reference
    assert scores.shape == ref_scores.shape and ids.shape == ref_ids.shape
    assert np.abs(scores - ref_scores).max() <= score_tol
    top2 = np.sort(ref_scores, axis=-1)[..., -2:]
    clear = (top2[..., 1] - top2[..., 0]) >= 1e-4
    assert clear.mean() > 0.5  # most pixels are compared
    np.testing.assert_array_equal(ids[clear], ref_ids[clear])


@pytest.mark.slow
def test_cli_export_at_640x1280(tmp_path, capsys):
    """The paper's frame size (1280×640, batch 1): both formats with the CLI's check, and the
    ONNX file against the model applied directly."""
    pytest.importorskip("jax2onnx")
    pytest.importorskip("onnxruntime")
    code = ex.main(["--workdir", str(tiny_workdir()), "--height", "640", "--width", "1280",
                    "--out", str(tmp_path), "--check"])
    assert code == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["onnx"] == str(tmp_path / "model_640x1280.onnx")
    for key in ("onnx_check", "stablehlo_check"):
        assert report[key]["max_score_diff"] <= 1e-5, report
    images = artifact.sample_images(640, 1280)
    scores, ids = onnx.OnnxRunner(report["onnx"])(images)
    assert scores.shape == (1, 640, 1280, 11)
    assert_same_as_model(_direct_reference(images), scores, ids)


def test_onnx_applies_the_runs_resize_and_answers_like_predict(sharpened, tmp_path):
    """A run evaluated at the training size (32×48), exported for 45×61 frames: the ONNX model
    resizes as ``predict`` does and gives its ids; without the resize they would differ."""
    pytest.importorskip("jax2onnx")
    pytest.importorskip("onnxruntime")
    p, _, images, _ = sharpened
    variables = _sharp_variables(p)
    at_eval = Predictor(p.model, variables, p.class_table, resize_to=SIZE)
    spec = artifact.input_spec(H, W, 1)
    meta = artifact.sidecar(spec.shape, p.class_table, fmt="onnx",
                            info={"preprocessing": artifact.preprocessing((H, W), SIZE)})
    path = onnx.export_onnx(at_eval.export_function(), spec, tmp_path / "m.onnx", meta)
    runner = onnx.OnnxRunner(path)
    as_is = Predictor(p.model, variables, p.class_table)
    for image in images:
        ids = at_eval.predict(image)
        assert np.mean(runner(image[None])[1][0] == ids) >= 0.999
        assert np.mean(as_is.predict(image) == ids) < 0.99  # the resize matters here
    steps = runner.meta["preprocessing"]
    assert steps["input_size"] == [H, W] and steps["network_size"] == list(SIZE)
    assert steps["normalisation"]["mean"][0] == pytest.approx(123.675)


def test_cli_records_the_eval_size_and_checks_against_predict(tmp_path, capsys):
    """The CLI on a run with ``data.eval_size``: the sidecar says what the artefact does, the
    check compares with ``predict``, and no onnx_ir warning is printed."""
    pytest.importorskip("jax2onnx")
    workdir = tmp_path / "run"
    shutil.copytree(tiny_workdir(), workdir)
    config = json.loads((workdir / "config.json").read_text())
    config["data"]["eval_size"] = list(SIZE)
    (workdir / "config.json").write_text(json.dumps(config))
    code = ex.main(["--workdir", str(workdir), "--height", str(H), "--width", str(W),
                    "--format", "onnx", "--out", str(tmp_path / "out"), "--check"])
    captured = capsys.readouterr()
    assert code == 0 and "onnx_ir" not in captured.err and "WARNING" not in captured.err
    report = json.loads(captured.out.strip().splitlines()[-1])
    assert report["network_size"] == list(SIZE) and report["onnx_check"]["same_ids"] >= 0.999
    meta = json.loads(artifact.sidecar_path(report["onnx"]).read_text())
    assert meta["preprocessing"]["network_size"] == list(SIZE)
    assert meta["input_shape"] == [1, H, W, 3]
    images = scenes(2, size=(H, W))[0]
    runner, predictor = onnx.OnnxRunner(report["onnx"]), Predictor.from_workdir(workdir)
    assert predictor.resize_to == SIZE
    for image in images:
        assert np.mean(runner(image[None])[1][0] == predictor.predict(image)) >= 0.999


def test_cli_and_loader_errors_name_the_file(tmp_path, capsys):
    assert ex.main(["--workdir", str(tmp_path / "nowhere"), "--height", "8", "--width", "8",
                    "--format", "stablehlo"]) == 1
    assert "nowhere" in capsys.readouterr().err
    bad = tmp_path / "bad.jaxexport"
    bad.write_bytes(b"not a module")
    with pytest.raises(artifact.ExportError, match="sidecar"):
        artifact.load_stablehlo(bad)
    artifact.sidecar_path(bad).write_text(json.dumps({"input_shape": [1, 8, 8, 3], "classes": {}}))
    with pytest.raises(artifact.ExportError, match="bad.jaxexport"):
        artifact.load_stablehlo(bad)
