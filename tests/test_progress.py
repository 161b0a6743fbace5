"""What a training prints: the start-up summary and a pace that leaves out the compilation."""

from __future__ import annotations

import itertools

from _tiny_net import tiny_config

from sfs_jax.training import progress, train


def test_the_pace_and_eta_leave_out_the_first_step(monkeypatch):
    times = iter([0.0, 52.0, 58.5, 65.0, 71.5])  # a 52 s first step (compilation), then 6.5 s
    monkeypatch.setattr(progress, "clock", lambda: next(times))
    pace = progress.Pace(start=0, total=120)
    assert pace.step_done(1) == 52.0
    assert pace.postfix() == "eta ?"  # nothing to measure a pace on yet
    pace.step_done(2)
    pace.step_done(3)
    assert pace.seconds_per_step() == 6.5  # (65 - 52) / 2 steps: the compile is left out
    assert pace.eta() == 6.5 * 117
    assert pace.postfix() == "6.50 s/step, eta 12:40"


def test_a_run_prints_its_summary_and_says_it_compiles(tmp_path, capsys, monkeypatch):
    ticks = itertools.count()
    monkeypatch.setattr(progress, "clock", lambda: 30.0 * next(ticks))
    train.run(tiny_config(), tmp_path)
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "data: synthetic (train 8, val 2 images); batch 2, crop (16, 16)"
    assert out[1].startswith("classes: 11 (Non-traversable, Asphalt road, ")
    assert out[2] == "model: tiny_rel, 167 parameters; from scratch"
    assert out[3].startswith("devices: 1 × cpu") and out[3].endswith(
        f"{progress.cpu_threads()} CPU threads")
    assert out[4].startswith("training: 4 steps from step 0")
    assert out[5] == "compiling the training step (the first step takes longer)…"
    assert out[6] == "compiled and ran the first step in 30.0 s"
