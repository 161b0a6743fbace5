"""The budget rule (val mIoU gains < 0.5 points over the last quarter) and its CLI."""

import json

import pytest

from sfs_jax.studies import budget


def test_plateau_rule_by_hand():
    steps = [200, 400, 600, 800]
    # last quarter starts at 600: gain = 0.504 - 0.500 = 0.4 points < 0.5 -> plateau
    flat = budget.plateau(steps, [0.30, 0.45, 0.500, 0.504])
    assert flat["ref_step"] == 600 and flat["plateau"] is True
    assert flat["gain"] == pytest.approx(0.004)
    rising = budget.plateau(steps, [0.30, 0.45, 0.50, 0.506])
    assert rising["plateau"] is False and rising["gain"] == pytest.approx(0.006)
    # a drop is not a rise; best is where the curve peaked
    dropped = budget.plateau(steps, [0.30, 0.52, 0.50, 0.49])
    assert dropped["plateau"] is True and dropped["best_step"] == 400
    assert budget.plateau([800], [0.5])["plateau"] is None  # too short to tell
    with pytest.raises(ValueError):
        budget.plateau([1, 2], [0.1])


def _workdir(path, rows, steps=600):
    path.mkdir()
    (path / "config.json").write_text(json.dumps({"train": {"steps": steps}}))
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_cli_reads_curves_keeps_the_resumed_row_and_writes_all(tmp_path, capsys):
    iou = {"Traversable curb": 0.2, "Non-traversable curb": 0.3}
    a = _workdir(tmp_path / "a", [
        {"step": 50, "loss": 1.0},
        {"step": 200, "val_miou": 0.3, "val_iou": iou},
        {"step": 400, "val_miou": 0.1},  # before a crash; the resumed run's row replaces it
        {"step": 400, "val_miou": 0.40, "val_iou": iou},
        {"step": 600, "val_miou": 0.404, "val_iou": iou}])
    b = _workdir(tmp_path / "b", [{"step": 200, "val_miou": 0.2}], steps=600)
    out = tmp_path / "out"
    assert budget.main([str(a), str(b), "--labels", "vanilla", "DCRM", "--out", str(out)]) == 0
    assert '"label": "vanilla"' in capsys.readouterr().out
    runs = json.loads((out / "budget.json").read_text())
    assert runs[0]["curve"]["step"] == [200, 400, 600]
    assert runs[0]["curve"]["miou"] == [0.3, 0.40, 0.404]
    assert runs[0]["plateau"] is True and runs[0]["complete"] is True
    assert runs[1]["complete"] is False and runs[1]["plateau"] is None
    assert runs[1]["curve"]["Traversable curb"] == [None]
    assert (out / "budget.png").stat().st_size > 0
    assert "| vanilla | 600 (600) |" in (out / "budget.md").read_text()


def test_cli_names_a_workdir_without_metrics(tmp_path, capsys):
    assert budget.main([str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 1
    assert "nope" in capsys.readouterr().err
