"""Sweeps: grid expansion, run naming, validation before any run, skipping, resuming, failures."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import ml_collections
import pytest

import sfs_jax
from sfs_jax import config as config_lib
from sfs_jax.studies import naming, record, runner, sweep_cli
from sfs_jax.studies import spec as spec_lib

REPO = Path(__file__).resolve().parents[1]


def tiny_sweep(**changes):
    spec = {"name": "t", "base": config_lib.base_config(),
            "grid": {"model.name": ["bisenet", "swiftnet"], "model.dcrm.enabled": [False, True]},
            "seeds": [0, 1], "group_by": ["model.name", "model.dcrm.enabled"]}
    spec.update(changes)
    return spec_lib.sweep_from_dict(spec)


class FakeRun:
    """Writes config.json + eval.json like train.run; can fail or be 'killed' on chosen runs."""

    def __init__(self, fail=(), interrupt=(), exc=KeyboardInterrupt):
        self.calls: list[str] = []
        self.fail, self.interrupt, self.exc = set(fail), set(interrupt), exc

    def __call__(self, config, workdir):
        workdir = Path(workdir)
        key = f"{config.model.name}-{config.model.dcrm.enabled}-{config.seed}"
        self.calls.append(key)
        (workdir / "config.json").write_text(config_lib.to_json(config))
        if key in self.interrupt:
            (workdir / "checkpoints").mkdir(exist_ok=True)  # half done: resumable, not finished
            raise self.exc()
        if key in self.fail:
            raise RuntimeError(f"boom in {key}")
        miou = 0.5 + 0.1 * config.model.dcrm.enabled + 0.01 * config.seed
        (workdir / "eval.json").write_text(json.dumps(
            {"miou": miou, "iou": {"a": miou, "b": None}, "num_images": 3}))
        return {"miou": miou}


# ----------------------------------------------------------------------------- expansion


def test_product_order_and_size():
    runs = spec_lib.product({"a": [1, 2, 3], "b": ["x", "y"]})
    assert runs == [{"a": a, "b": b} for a in (1, 2, 3) for b in ("x", "y")]
    with pytest.raises(spec_lib.SweepError, match="'b'"):
        spec_lib.product({"a": [1], "b": "xy"})


def test_one_at_a_time_around_centre():
    runs = spec_lib.one_at_a_time({"lr": 0.01, "wd": 5e-4}, {"lr": [0.1, 0.01, 0.001],
                                                              "wd": [5e-5, 5e-4]})
    assert runs == [{"lr": 0.01, "wd": 5e-4}, {"lr": 0.1, "wd": 5e-4}, {"lr": 0.001, "wd": 5e-4},
                    {"lr": 0.01, "wd": 5e-5}]
    with pytest.raises(spec_lib.SweepError, match="power"):
        spec_lib.one_at_a_time({"lr": 0.01}, {"power": [0.9]})


def test_expand_crosses_seeds_and_layers_overrides():
    sweep = tiny_sweep(fixed={"train.steps": 7})
    runs = spec_lib.expand(sweep, {"train.lr": 0.5})
    assert len(runs) == 4 * 2
    first = runs[0]
    assert first.name == "model.name=bisenet,dcrm.enabled=False/seed=0"
    assert first.overrides == {"train.steps": 7, "model.name": "bisenet",
                               "model.dcrm.enabled": False, "seed": 0, "train.lr": 0.5}
    assert [r.seed for r in runs[:2]] == [0, 1]
    assert len({r.group for r in runs}) == 4


def test_both_table2_files_have_the_papers_rows():
    """The paper's data and the synthetic benchmark ablate DCRM the same way, the static row
    being a k×k convolution on the scores (the paper's wording), not the pooled shared matrix."""
    paper, synthetic = (spec_lib.load_sweep(REPO / "experiments" / f"{n}.py")
                        for n in ("table2_ablation", "table2_synthetic"))
    assert paper.entries == synthetic.entries and paper.fixed == synthetic.fixed
    assert paper.seeds == synthetic.seeds == (0, 1, 2, 3, 4)
    assert paper.base != synthetic.base
    rows = dict(paper.entries)
    assert list(rows) == ["vanilla", "DCRM", "static conv 3x3", "DCRM without ASN",
                          "pooled shared matrix"]
    assert (rows["static conv 3x3"]["model.dcrm.filter"],
            rows["static conv 3x3"]["model.dcrm.conv_kernel"]) == ("conv", 3)
    assert rows["pooled shared matrix"]["model.dcrm.filter"] == "static"


def test_table_sweep_files_expand_to_the_papers_sizes():
    sizes = {"table1_dcrm": 30, "table2_ablation": 25, "table3_compare": 45,
             "table4_hparams": 35}
    for name, size in sizes.items():
        sweep = spec_lib.load_sweep(REPO / "experiments" / f"{name}.py")
        runs = spec_lib.expand(sweep)
        assert len(runs) == size, name
        configs = spec_lib.build_configs(sweep, runs)
        assert len(configs) == size
    t3 = spec_lib.load_sweep(REPO / "experiments" / "table3_compare.py")
    nets = {(c.model.name, c.model.dcrm.enabled)
            for c in spec_lib.build_configs(t3, spec_lib.expand(t3)).values()}
    assert nets == {("bisenet", True), ("swiftnet", True), ("afpnet", True),
                    *((n, d) for n in ("segnet", "inception_fcn", "erfpspnet")
                      for d in (False, True))}
    t4 = spec_lib.load_sweep(REPO / "experiments" / "table4_hparams.py")
    settings = {(c.train.lr, c.train.weight_decay, c.train.power)
                for c in spec_lib.build_configs(t4, spec_lib.expand(t4)).values()}
    assert settings == {(0.01, 5e-4, 0.9), (0.1, 5e-4, 0.9), (0.001, 5e-4, 0.9),
                        (0.01, 5e-5, 0.9), (0.01, 5e-3, 0.9), (0.01, 5e-4, 0.85),
                        (0.01, 5e-4, 0.95)}


def test_names_deterministic_unique_and_filesystem_safe():
    sweep = tiny_sweep(runs={"static filter/odd 'name'": {"model.dcrm.filter": "static"}},
                       grid={"data.crop": [(64, 96)], "train.lr": [0.1, 1e-5]})
    a = [r.name for r in spec_lib.expand(sweep)]
    b = [r.name for r in spec_lib.expand(tiny_sweep(
        runs={"static filter/odd 'name'": {"model.dcrm.filter": "static"}},
        grid={"data.crop": [(64, 96)], "train.lr": [0.1, 1e-5]}))]
    assert a == b
    assert len(set(a)) == len(a)
    for name in a:
        group, seed = name.split("/")
        assert re.fullmatch(r"[A-Za-z0-9._=,+\-]+", group), name
        assert re.fullmatch(r"seed=\d", seed)
        assert not group.startswith(".")
    assert a[0] == "static_filter_odd__name_/seed=0"
    assert "crop=64x96,lr=1e-05/seed=1" in a


def test_abbreviations_keep_keys_apart():
    ab = naming.abbreviations(["train.lr", "model.dcrm.enabled", "model.name", "a.x.pool",
                                  "b.x.pool", "seed"])
    assert ab == {"train.lr": "lr", "model.dcrm.enabled": "dcrm.enabled",
                  "model.name": "model.name", "a.x.pool": "a.x.pool", "b.x.pool": "b.x.pool",
                  "seed": "seed"}


def test_colliding_names_and_bad_sweep_keys_are_errors():
    with pytest.raises(spec_lib.SweepError, match="share the workdir"):
        spec_lib.expand(tiny_sweep(grid=None, runs=[{"data.root": "a/b"}, {"data.root": "a_b"}]))
    with pytest.raises(spec_lib.SweepError, match="gridd"):
        spec_lib.sweep_from_dict({"base": "x.py", "gridd": {}})
    with pytest.raises(spec_lib.SweepError, match="model.name"):
        spec_lib.expand(tiny_sweep(), {"model.name": "afpnet"})


# ----------------------------------------------------------------------------- running


def test_unknown_key_fails_before_any_run(tmp_path):
    fake = FakeRun()
    # Only the last run has the typo: the whole grid is validated first.
    sweep = tiny_sweep(runs=[{"train.lr": 0.1}, {"train.lrr": 0.2}], grid=None)
    with pytest.raises(spec_lib.SweepError, match="train.lrr"):
        runner.run_sweep(sweep, tmp_path, run_fn=fake, progress=False)
    assert fake.calls == []
    assert not (tmp_path / "sweep.json").exists()
    with pytest.raises(spec_lib.SweepError, match="--set: unknown config key 'data.nope'"):
        runner.run_sweep(tiny_sweep(), tmp_path, set_overrides=["data.nope=1"], run_fn=fake,
                            progress=False)
    assert fake.calls == []


def test_runs_all_then_skips_finished(tmp_path):
    fake = FakeRun()
    result = runner.run_sweep(tiny_sweep(), tmp_path, run_fn=fake, progress=False,
                                 set_overrides=["train.steps=3"])
    assert result.ok and len(fake.calls) == 8 and len(set(fake.calls)) == 8
    config = json.loads((tmp_path / "model.name=swiftnet,dcrm.enabled=True/seed=1/config.json")
                        .read_text())
    assert config["train"]["steps"] == 3 and config["model"]["name"] == "swiftnet"
    record = json.loads((tmp_path / "sweep.json").read_text())
    assert [r["state"] for r in record["runs"]] == ["done"] * 8
    assert (tmp_path / "summary.md").is_file() and (tmp_path / "summary.png").is_file()
    again = FakeRun()
    result = runner.run_sweep(tiny_sweep(), tmp_path, run_fn=again, progress=False,
                                 set_overrides=["train.steps=3"])
    assert again.calls == [] and result.ok
    # The same folder with another budget is refused rather than silently mixed.
    with pytest.raises(spec_lib.SweepError, match="train.steps"):
        runner.run_sweep(tiny_sweep(), tmp_path, run_fn=again, progress=False,
                            set_overrides=["train.steps=4"])


def test_each_run_records_the_code_it_trained_on(tmp_path, monkeypatch):
    """A pair's partner trained later must run on its partner's code: run.json (so sweep.json and
    the archive too) names the commit and whether the checkout was modified, and a run resumed on
    other code lists both versions."""
    here = record.code_version()
    assert here["version"] == sfs_jax.__version__
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True,
                          text=True) if shutil.which("git") else None
    if head and head.returncode == 0 and Path(sfs_jax.__file__).resolve().parents[1] == REPO:
        assert here["commit"] == head.stdout.strip() and isinstance(here["modified"], bool)
    assert record.code_version(tmp_path) == {"version": sfs_jax.__version__}  # no checkout
    sweep_dir = tmp_path / "sweep"
    with pytest.raises(KeyboardInterrupt):
        runner.run_sweep(tiny_sweep(), sweep_dir, run_fn=FakeRun(interrupt={"bisenet-False-0"}),
                         progress=False, aggregate=False)
    later = {"version": "9", "commit": "f" * 40, "modified": True}
    monkeypatch.setattr(record, "code_version", lambda: later)
    assert runner.run_sweep(tiny_sweep(), sweep_dir, run_fn=FakeRun(), progress=False,
                            aggregate=False).ok
    runs = {r["name"]: r for r in json.loads((sweep_dir / "sweep.json").read_text())["runs"]}
    resumed, fresh = (f"model.name=bisenet,dcrm.enabled=False/seed={k}" for k in (0, 1))
    assert runs[resumed]["code"] == [here, later] and runs[fresh]["code"] == [later]
    assert json.loads((sweep_dir / resumed / "run.json").read_text())["code"] == [here, later]
    assert runner.run_sweep(tiny_sweep(), sweep_dir, run_fn=FakeRun(), progress=False,
                            aggregate=False).ok  # nothing left to train: the record stays
    assert json.loads((sweep_dir / resumed / "run.json").read_text())["code"] == [here, later]


@pytest.mark.parametrize("exc", [KeyboardInterrupt, SystemExit])
def test_killed_sweep_resumes_only_unfinished_runs(tmp_path, exc):
    killed = FakeRun(interrupt={"swiftnet-False-0"}, exc=exc)
    with pytest.raises(exc):
        runner.run_sweep(tiny_sweep(), tmp_path, run_fn=killed, progress=False,
                            aggregate=False)
    assert killed.calls == ["bisenet-False-0", "bisenet-False-1", "bisenet-True-0",
                            "bisenet-True-1", "swiftnet-False-0"]
    record = json.loads((tmp_path / "sweep.json").read_text())
    states = {r["name"]: r["state"] for r in record["runs"]}
    assert states["model.name=swiftnet,dcrm.enabled=False/seed=0"] == "interrupted"
    assert list(states.values()).count("done") == 4
    resumed = FakeRun()
    assert runner.run_sweep(tiny_sweep(), tmp_path, run_fn=resumed, progress=False).ok
    # The interrupted run's workdir (with its checkpoint) is handed back to run_fn to resume.
    assert resumed.calls == ["swiftnet-False-0", "swiftnet-False-1", "swiftnet-True-0",
                             "swiftnet-True-1"]
    assert (tmp_path / "model.name=swiftnet,dcrm.enabled=False/seed=0/checkpoints").is_dir()


def test_failed_run_is_recorded_and_others_continue(tmp_path):
    sweep_file = tmp_path / "s.py"
    sweep_file.write_text(
        "from sfs_jax.config import base_config\n"
        "def get_sweep():\n"
        "    return {'base': base_config(), 'grid': {'model.name': ['bisenet', 'swiftnet'],"
        " 'model.dcrm.enabled': [False, True]}, 'seeds': [0, 1],"
        " 'group_by': ['model.name', 'model.dcrm.enabled']}\n")
    fake = FakeRun(fail={"bisenet-True-1"})
    out = tmp_path / "out"
    rc = sweep_cli.main([str(sweep_file), "--workdir", str(out), "--no-progress"], run_fn=fake)
    assert rc == 1
    assert len(fake.calls) == 8
    bad = out / "model.name=bisenet,dcrm.enabled=True/seed=1"
    err = json.loads((bad / "error.json").read_text())
    assert "boom in bisenet-True-1" in err["error"] and "Traceback" in err["traceback"]
    record = json.loads((out / "sweep.json").read_text())
    entry = next(r for r in record["runs"] if r["name"] == bad.relative_to(out).as_posix())
    assert entry["state"] == "failed" and "RuntimeError: boom" in entry["error"]
    assert sum(r["state"] == "done" for r in record["runs"]) == 7
    summary = (out / "summary.md").read_text()
    assert "Failures" in summary and "boom in bisenet-True-1" in summary
    # A second invocation retries only the failed run; success clears its error.
    retry = FakeRun()
    kept = tmp_path / "kept"
    assert sweep_cli.main([str(sweep_file), "--workdir", str(out), "--no-progress",
                           "--archive", str(kept)], run_fn=retry) == 0
    assert retry.calls == ["bisenet-True-1"] and not (bad / "error.json").exists()
    assert len(list(kept.glob("*/seed=*/eval.json"))) == 8  # every finished run, not only this one


def test_cli_dry_run_only_and_unknown_key(tmp_path, capsys):
    sweep_file = tmp_path / "s.py"
    sweep_file.write_text(
        "def get_sweep():\n"
        "    return {'base': 'configs/default.py', 'grid': {'model.dcrm.enabled': [False, True]},"
        " 'seeds': [0, 1, 2]}\n")
    fake = FakeRun()
    assert sweep_cli.main([str(sweep_file), "--workdir", str(tmp_path / "o"), "--dry-run"],
                          run_fn=fake) == 0
    out = capsys.readouterr().out
    assert fake.calls == [] and "6 runs" in out and "dcrm.enabled=True/seed=2" in out
    assert not (tmp_path / "o").exists()
    assert sweep_cli.main([str(sweep_file), "--workdir", str(tmp_path / "o"), "--only",
                           "seed=2", "--no-progress"], run_fn=fake) == 0
    assert fake.calls == ["bisenet-False-2", "bisenet-True-2"]
    assert sweep_cli.main([str(sweep_file), "--workdir", str(tmp_path / "o"),
                           "--set", "train.bogus=1"], run_fn=fake) == 2
    assert "train.bogus" in capsys.readouterr().err
    assert len(fake.calls) == 2


def test_subprocess_config_file_round_trips(tmp_path):
    config = config_lib.apply_overrides(config_lib.base_config(),
                                        {"model.name": "swiftnet", "data.crop": [32, 48]})
    path = runner._write_config_file(tmp_path, config)
    loaded = config_lib.load_config_file(path)
    assert isinstance(loaded, ml_collections.ConfigDict)
    assert config_lib.to_json(loaded) == config_lib.to_json(config)
    assert loaded.data.crop == (32, 48)


@pytest.mark.slow
def test_subprocess_failure_is_recorded_with_the_log_tail(tmp_path):
    # The child `python -m sfs_jax.train` stops at model creation, before any compilation.
    sweep = tiny_sweep(grid=None, runs=[{"model.name": "no_such_net"}], seeds=None)
    result = runner.run_sweep(sweep, tmp_path, run_fn=runner.run_in_subprocess,
                                 progress=False, aggregate=False)
    assert result.failed == ["model.name=no_such_net"]
    err = json.loads((tmp_path / "model.name=no_such_net" / "error.json").read_text())
    assert "exited with status 1" in err["error"] and "no_such_net" in err["error"]
    assert (tmp_path / "model.name=no_such_net" / "sweep_config.py").is_file()


def fake_evaluations(monkeypatch, sweep_dir, broken=()):
    """Replace the evaluation of a split by one writing a fixed ``eval_<split>.json``; returns
    the (run, split, checkpoint) calls. Runs in ``broken`` raise instead."""
    from sfs_jax.training import evaluate

    calls = []

    def fake_evaluate(workdir, *, split, checkpoint, out, progress):
        name = Path(workdir).relative_to(sweep_dir).as_posix()
        calls.append((name, split, checkpoint))
        if name in broken:
            raise ValueError("no test split here")
        Path(out).write_text(json.dumps({"miou": 0.25, "iou": {"a": 0.25, "b": None},
                                         "num_images": 2, "split": split}))
        return {}, Path(out)

    monkeypatch.setattr(evaluate, "evaluate_workdir", fake_evaluate)
    return calls


def test_eval_split_evaluates_each_finished_run_once(tmp_path, monkeypatch):
    broken = {"model.name=swiftnet,dcrm.enabled=True/seed=1"}
    calls = fake_evaluations(monkeypatch, tmp_path, broken)
    result = runner.run_sweep(tiny_sweep(), tmp_path, run_fn=FakeRun(), progress=False,
                                 eval_splits=["test"])
    assert len(calls) == 8 and {c[1:] for c in calls} == {("test", "best")}
    assert not result.ok and result.failed == []
    assert result.eval_failed == ["model.name=swiftnet,dcrm.enabled=True/seed=1: test"]
    test_summary = (tmp_path / "summary_test.md").read_text()
    assert "25.00" in test_summary and (tmp_path / "summary_test.csv").is_file()
    assert "25.00" not in (tmp_path / "summary.md").read_text()  # eval.json's table untouched
    # Again: no run retrains, and only the run without eval_test.json is evaluated.
    calls.clear()
    broken.clear()
    again = FakeRun()
    assert runner.run_sweep(tiny_sweep(), tmp_path, run_fn=again, progress=False,
                               eval_splits=["test"]).ok
    assert again.calls == [] and [c[0] for c in calls] == [
        "model.name=swiftnet,dcrm.enabled=True/seed=1"]


def test_eval_split_follows_each_run_so_a_killed_sweep_keeps_them(tmp_path, monkeypatch):
    calls = fake_evaluations(monkeypatch, tmp_path)
    with pytest.raises(KeyboardInterrupt):  # the fifth run is killed
        runner.run_sweep(tiny_sweep(), tmp_path, run_fn=FakeRun(interrupt={"swiftnet-False-0"}),
                         progress=False, eval_splits=["test"])
    finished = sorted(p.parent.relative_to(tmp_path).as_posix()
                      for p in tmp_path.glob("*/seed=*/eval.json"))
    assert len(finished) == 4
    assert sorted(c[0] for c in calls) == finished
    assert all((tmp_path / name / "eval_test.json").is_file() for name in finished)
    # A finished run without the file is evaluated before the next run trains (and is killed).
    (tmp_path / finished[0] / "eval_test.json").unlink()
    calls.clear()
    with pytest.raises(KeyboardInterrupt):
        runner.run_sweep(tiny_sweep(), tmp_path, run_fn=FakeRun(interrupt={"swiftnet-False-0"}),
                         progress=False, eval_splits=["test"])
    assert [c[0] for c in calls] == [finished[0]]


def test_archive_follows_each_run_so_a_lost_machine_keeps_them(tmp_path, monkeypatch):
    fake_evaluations(monkeypatch, tmp_path / "scratch")
    kept = tmp_path / "kept"
    with pytest.raises(KeyboardInterrupt):  # the fifth run is killed
        runner.run_sweep(tiny_sweep(), tmp_path / "scratch", progress=False,
                         run_fn=FakeRun(interrupt={"swiftnet-False-0"}), eval_splits=["test"],
                         archive_dir=kept)
    archived = sorted(p.parent.relative_to(kept).as_posix() for p in kept.glob("*/*/eval.json"))
    assert len(archived) == 4
    assert all((kept / name / "eval_test.json").is_file() for name in archived)
    assert not list(kept.rglob("checkpoints"))
    # The machine is gone: a bare folder elsewhere trains only what the archive lacks.
    calls = fake_evaluations(monkeypatch, tmp_path / "next")
    listing = runner.run_sweep(tiny_sweep(), tmp_path / "next", run_fn=FakeRun(), dry_run=True,
                               archive_dir=kept)
    assert sorted(listing.states.values()).count("archived") == 4
    rest = FakeRun()
    assert runner.run_sweep(tiny_sweep(), tmp_path / "next", run_fn=rest, progress=False,
                            eval_splits=["test"], archive_dir=kept).ok
    assert len(rest.calls) == 4 and len(calls) == 4  # neither retrained nor re-evaluated
    record = json.loads((kept / "sweep.json").read_text())
    assert [r["state"] for r in record["runs"]] == ["done"] * 8
    assert (kept / "summary_test.md").read_text().count("| done |") == 8  # its own summary


# ----------------------------------------------------------------------------- time limit


class Stopped(Exception):
    """Stands in for the trainer's ``TrainingStopped`` (a checkpoint at a step boundary)."""

    def __init__(self, signum=None):
        super().__init__("stopped")
        self.signum = signum


@pytest.fixture
def trainer_stops(monkeypatch):
    """The trainer's stop exception, as the runner finds it once training has loaded."""
    import sys
    import types

    monkeypatch.setitem(sys.modules, "sfs_jax.training.signals",
                        types.SimpleNamespace(TrainingStopped=Stopped))


class StoppingRun(FakeRun):
    """Stops the chosen runs on their first attempt, with ``signum`` (None: the time budget)."""

    def __init__(self, stop=(), signum=None):
        super().__init__()
        self.stop, self.signum, self.limits = set(stop), signum, []

    def __call__(self, config, workdir):
        key = f"{config.model.name}-{config.model.dcrm.enabled}-{config.seed}"
        self.limits.append(config.train.max_minutes)
        if key in self.stop:
            self.stop.discard(key)
            self.calls.append(key)
            (Path(workdir) / "config.json").write_text(config_lib.to_json(config))
            raise Stopped(self.signum)
        return super().__call__(config, workdir)


def test_a_run_stopped_at_the_time_limit_is_resumed_by_the_next_call(tmp_path, trainer_stops):
    sweep = tiny_sweep(grid={"model.name": ["bisenet"]}, group_by=["model.name"])
    first = StoppingRun(stop={"bisenet-True-0"})
    result = runner.run_sweep(sweep, tmp_path, run_fn=first, progress=False, time_limit=30)
    assert result.ok and result.stopped == ["model.name=bisenet/seed=0"]
    assert result.ran == ["model.name=bisenet/seed=1"] and first.limits == [30.0, 30.0]
    assert result.states["model.name=bisenet/seed=0"] not in runner.FINISHED
    record = json.loads((tmp_path / "sweep.json").read_text())
    assert [r["state"] for r in record["runs"]] == ["stopped", "done"]
    # The limit is no part of the experiment: the next call resumes it with another limit or none.
    again = StoppingRun()
    assert runner.run_sweep(sweep, tmp_path, run_fn=again, progress=False).ok
    assert again.calls == ["bisenet-True-0"] and again.limits == [0.0]
    with pytest.raises(spec_lib.SweepError, match="--time-limit must be a positive"):
        runner.run_sweep(sweep, tmp_path, run_fn=again, progress=False, time_limit=0)


def test_a_run_returning_without_eval_under_a_time_limit_is_stopped_not_failed(tmp_path):
    def stops(config, workdir):
        (Path(workdir) / "config.json").write_text(config_lib.to_json(config))

    sweep = tiny_sweep(grid={"model.name": ["bisenet"]}, seeds=[0], group_by=["model.name"])
    result = runner.run_sweep(sweep, tmp_path / "a", run_fn=stops, progress=False, time_limit=5)
    assert result.ok and result.stopped == ["model.name=bisenet/seed=0"]
    result = runner.run_sweep(sweep, tmp_path / "b", run_fn=stops, progress=False)
    assert result.failed == ["model.name=bisenet/seed=0"]  # without a limit it is a bug


def test_the_sweep_cli_exits_3_for_a_stopped_run_and_ends_on_the_warning_signal(
        tmp_path, trainer_stops, capsys):
    import signal

    sweep_file = tmp_path / "s.py"
    sweep_file.write_text("from sfs_jax.config import base_config\n"
                          "def get_sweep():\n"
                          "    return {'base': base_config(), 'seeds': [0, 1]}\n")
    args = [str(sweep_file), "--workdir", str(tmp_path / "out"), "--no-progress"]
    budget = StoppingRun(stop={"bisenet-True-0"})
    assert sweep_cli.main([*args, "--time-limit", "1"], run_fn=budget) == 3
    assert len(budget.calls) == 2 and "stopped at the time limit" in capsys.readouterr().err
    warned = StoppingRun(stop={"bisenet-True-0"}, signum=signal.SIGUSR1)
    os_handler = signal.getsignal(signal.SIGUSR1)
    assert sweep_cli.main(args, run_fn=warned) == 3  # the job's end is near: the sweep stops
    assert warned.calls == ["bisenet-True-0"]
    assert "signal SIGUSR1" in capsys.readouterr().err
    assert signal.getsignal(signal.SIGUSR1) == os_handler  # the sweep's handler is gone again
    assert sweep_cli.main(args, run_fn=FakeRun()) == 0
