"""``python -m sfs_jax.predict``: images, folders, globs and videos in; masks, overlays,
traversability maps, summaries and an overlay video out; unreadable inputs reported, not fatal."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _fixtures import SIZE, scenes, tiny_predictor, tiny_workdir

from sfs_jax.deploy import predict
from sfs_jax.deploy import video as video_lib
from sfs_jax.deploy.predictor import Predictor


def test_video_round_trip(tmp_path):
    frames = scenes(5)[0]
    path = video_lib.write_video(tmp_path / "clip.mp4", frames, fps=7.0)
    info = video_lib.video_info(path)
    assert (info.height, info.width, info.frame_count) == (*SIZE, 5)
    assert info.fps == pytest.approx(7.0)
    back = video_lib.read_video(path)
    assert back.shape == frames.shape and back.dtype == np.uint8
    # lossy codec, but the same pictures in the same (RGB) order
    assert np.abs(back.astype(int) - frames.astype(int)).mean() < 20
    bgr = video_lib.read_video(path, color="bgr")
    np.testing.assert_array_equal(bgr, back[..., ::-1])


def test_images_read_write_and_errors(tmp_path):
    image = scenes(1)[0][0]
    path = video_lib.write_image(tmp_path / "a.png", image)
    np.testing.assert_array_equal(video_lib.read_image(path), image)
    np.testing.assert_array_equal(video_lib.read_image(path, color="bgr"), image[..., ::-1])
    grey = video_lib.write_image(tmp_path / "g.png", image[..., 0])
    assert video_lib.read_image(grey).shape == (*SIZE, 3)
    (tmp_path / "bad.png").write_bytes(b"\x89PNG definitely not an image")
    with pytest.raises(video_lib.MediaError, match="bad.png"):
        video_lib.read_image(tmp_path / "bad.png")
    with pytest.raises(video_lib.MediaError, match="missing.png"):
        video_lib.read_image(tmp_path / "missing.png")
    (tmp_path / "bad.mp4").write_bytes(b"nope")
    with pytest.raises(video_lib.MediaError, match="bad.mp4"):
        list(video_lib.iter_frames(tmp_path / "bad.mp4"))
    with pytest.raises(video_lib.MediaError, match="frame 1"), \
            video_lib.VideoWriter(tmp_path / "v.mp4", 5) as w:
        w.write(image)
        w.write(image[:-2])


def test_collect_inputs_globs_folders_and_missing(tmp_path):
    for name in ("b.png", "a.jpg", "notes.txt"):
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "empty").mkdir()
    sub = tmp_path / "sub"
    sub.mkdir()
    (sub / "a.png").write_bytes(b"x")
    found, failures = predict.collect_inputs(
        [str(tmp_path), str(tmp_path / "*.png"), str(sub / "a.png"), str(tmp_path / "none*.jpg"),
         str(tmp_path / "missing.png"), str(tmp_path / "empty")])
    assert found == [tmp_path / "a.jpg", tmp_path / "b.png", sub / "a.png"]  # no duplicates
    assert [why for _, why in failures] == ["no file matches this pattern", "not found",
                                            "folder holds no image or video"]
    assert predict.output_names(found) == ["a", "b", "a_1"]


def test_folder_with_a_corrupt_file_and_a_video(tmp_path, capsys):
    images = scenes(3)[0]
    inputs = tmp_path / "in"
    for i in range(2):
        video_lib.write_image(inputs / f"frame{i}.png", images[i])
    (inputs / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n corrupt")
    video_lib.write_video(inputs / "clip.mp4", np.repeat(images[2:3], 5, axis=0), fps=5)
    out = tmp_path / "out"
    code = predict.main(["--workdir", str(tiny_workdir()), str(inputs), "--out", str(out),
                         "--quiet", "--save-ids", "--save-codes"])
    captured = capsys.readouterr()
    assert code == 1
    assert "broken.png" in captured.err
    last = json.loads(captured.out.strip().splitlines()[-1])
    assert last["frames"] == 7 and last["failed"] == 1 and last["model_fps"] > 0
    for i in range(2):
        assert video_lib.read_image(out / "masks" / f"frame{i}.png").shape == (*SIZE, 3)
        for sub in ("overlays", "traversability"):  # PNG, a legend / key strip below
            picture = video_lib.read_image(out / sub / f"frame{i}.png")
            assert picture.shape[1:] == (SIZE[1], 3) and picture.shape[0] > SIZE[0]
        ids = video_lib.read_image(out / "ids" / f"frame{i}.png")[..., 0]
        np.testing.assert_array_equal(ids, tiny_predictor().predict(images[i]))
        codes = video_lib.read_image(out / "codes" / f"frame{i}.png")[..., 0]
        np.testing.assert_array_equal(codes, tiny_predictor().traversability(ids))
    assert not list((out / "overlays").glob("*.jpg"))
    info = video_lib.video_info(out / "videos" / "clip_overlay.mp4")
    assert (info.frame_count, info.height, info.width) == (5, *SIZE)
    summaries = json.loads((out / "summaries.json").read_text())
    assert set(summaries) == {"frame0.png", "frame1.png", "clip.mp4"}
    assert len(summaries["clip.mp4"]) == 5 and len(summaries["frame0.png"]["traversable"]) == 8
    report = json.loads((out / "report.json").read_text())
    assert [f["input"] for f in report["failures"]] == [str(inputs / "broken.png")]
    assert report["outputs"]["overlays"] == "png" and report["outputs"]["codes"] == "png"
    assert report["outputs"]["traversability_key"]["2"] == {"level": "traversable",
                                                            "color": [40, 180, 70]}


def test_bench_and_custom_policy(tmp_path, capsys):
    """The real workdir (no stand-in loader): ``--bench`` reports the run's model; a custom
    policy decides the traversability PNGs, checked pixel by pixel against the saved ids."""
    policy = tmp_path / "strict.yaml"
    policy.write_text("traversable: [Sidewalk]\nnot_traversable: [Grass, Asphalt road]\n")
    workdir = str(tiny_workdir())
    code = predict.main(["--workdir", workdir, "--bench", *map(str, SIZE), "--runs", "2",
                         "--policy", str(policy)])
    assert code == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["height"] == SIZE[0] and result["width"] == SIZE[1] and result["fps"] > 0
    assert result["model"] == "bisenet" and result["dcrm"] is True

    inputs, out = tmp_path / "in", tmp_path / "out"
    for i, image in enumerate(scenes(2)[0]):
        video_lib.write_image(inputs / f"f{i}.png", image)
    assert predict.main(["--workdir", workdir, str(inputs), "--out", str(out), "--quiet",
                         "--save-ids", "--policy", str(policy), "--overlay-format", "jpg"]) == 0
    green, red, grey = (40, 180, 70), (220, 40, 40), (64, 64, 64)  # traversability.COLORS
    for i in range(2):
        ids = video_lib.read_image(out / "ids" / f"f{i}.png")[..., 0]
        view = video_lib.read_image(out / "traversability" / f"f{i}.png")
        want = np.empty((*ids.shape, 3), np.uint8)
        want[:] = grey  # every class the strict policy does not list
        want[ids == 3] = green  # Sidewalk
        want[(ids == 7) | (ids == 1)] = red  # Grass, Asphalt road
        np.testing.assert_array_equal(view[: SIZE[0]], want)
        key = view[SIZE[0]:]  # every level's swatch, the unknown one only when present
        for colour in (green, red, (250, 180, 0)):
            assert (key == colour).all(-1).any(), colour
        assert (key == grey).all(-1).any() == (want == grey).all(-1).any()
        assert (out / "overlays" / f"f{i}.jpg").is_file()


def test_unknown_policy_class_fails_before_any_work(tmp_path, monkeypatch, capsys):
    policy = tmp_path / "typo.yaml"
    policy.write_text("traversable: [Sidewalkk]\n")
    base = tiny_predictor()
    monkeypatch.setattr(predict, "load_predictor", lambda args: Predictor(
        base.model, base.variables, base.class_table, policy=args.policy))
    code = predict.main(["--workdir", "unused", str(tmp_path), "--out",
                         str(tmp_path / "o"), "--policy", str(policy)])
    err = capsys.readouterr().err
    assert code == 1 and "Sidewalkk" in err and "typo.yaml" in err
    assert not (tmp_path / "o").exists()
