"""Results that outlive their machine: archiving a sweep's small files, and intervals over seeds
whose run folders are gone (``stats --earlier``)."""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import pytest

from sfs_jax import config as config_lib
from sfs_jax.studies import aggregate, archive, stats


def ev(miou: float, trav: float) -> dict:
    return {"miou": miou, "iou": {"Traversable curb": trav}, "num_images": 4, "split": "val"}


def config_json(seed: int, **overrides) -> str:
    return config_lib.to_json(config_lib.apply_overrides(config_lib.base_config(),
                                                         {"seed": seed, **overrides}))


def make_sweep(root: Path, evals: dict[str, dict | None], metrics: str = "1.0",
               **overrides) -> Path:
    """A sweep folder with one run per name; ``None`` = a started run without ``eval.json``."""
    runs = []
    for name, evaluation in evals.items():
        row, seed = name.split("/seed=")
        workdir = root / name
        (workdir / "checkpoints" / "100").mkdir(parents=True)
        (workdir / "checkpoints" / "100" / "state").write_bytes(b"\0" * 64)
        (workdir / "config.json").write_text(config_json(int(seed), **overrides))
        (workdir / "metrics.jsonl").write_text(f'{{"step": 100, "loss": {metrics}}}\n')
        if evaluation is not None:
            (workdir / "eval.json").write_text(json.dumps(evaluation))
            (workdir / "eval_test.json").write_text(json.dumps({**evaluation, "split": "test"}))
        runs.append({"name": name, "group": row, "label": row, "seed": int(seed),
                     "state": "running", "overrides": {"seed": int(seed)}})
    (root / "sweep.json").write_text(json.dumps({"name": "t2", "group_by": None, "runs": runs}))
    return root


def test_archive_copies_finished_runs_small_files_only(tmp_path):
    sweep = make_sweep(tmp_path / "scratch", {"vanilla/seed=0": ev(0.5, 0.1),
                                              "DCRM/seed=0": ev(0.6, 0.2),
                                              "DCRM/seed=1": None})
    out = tmp_path / "kept"
    assert sorted(archive.archive(sweep, out)) == ["DCRM/seed=0", "vanilla/seed=0"]
    kept = sorted(p.relative_to(out).as_posix() for p in out.rglob("*")
                  if p.is_file() and p.name != "sweep.json.lock")  # the lock is .gitignored
    assert kept == ["DCRM/seed=0/config.json", "DCRM/seed=0/eval.json",
                    "DCRM/seed=0/eval_test.json", "DCRM/seed=0/metrics.jsonl",
                    "sweep.json", "vanilla/seed=0/config.json", "vanilla/seed=0/eval.json",
                    "vanilla/seed=0/eval_test.json", "vanilla/seed=0/metrics.jsonl"]
    states = {r["name"]: r["state"] for r in json.loads((out / "sweep.json").read_text())["runs"]}
    assert states == {"vanilla/seed=0": "done", "DCRM/seed=0": "done",
                      "DCRM/seed=1": "not archived"}
    assert archive.archive(sweep, out) == []  # nothing new the second time
    results, _ = aggregate.load_results(out, "test")
    assert {r.name: r.eval["miou"] for r in results if r.eval} == {"vanilla/seed=0": 0.5,
                                                                    "DCRM/seed=0": 0.6}


def test_archive_keeps_runs_whose_machine_is_gone_and_refuses_other_results(tmp_path):
    out = tmp_path / "kept"
    archive.archive(make_sweep(tmp_path / "machine1", {"vanilla/seed=0": ev(0.5, 0.1),
                                                       "vanilla/seed=1": None}), out)
    # the next machine starts a bare sweep folder and finishes seed 1 only
    second = make_sweep(tmp_path / "machine2", {"vanilla/seed=0": None,
                                                "vanilla/seed=1": ev(0.55, 0.2)})
    first_record = json.loads((tmp_path / "machine1" / "sweep.json").read_text())
    first_record["runs"][0].update(started="2026-01-01T10:00:00", seconds=3600.0)
    (tmp_path / "machine1" / "sweep.json").write_text(json.dumps(first_record))
    archive.archive(tmp_path / "machine1", out)
    assert archive.archive(second, out) == ["vanilla/seed=1"]
    held = {r["name"]: r for r in json.loads((out / "sweep.json").read_text())["runs"]}
    assert {name: r["state"] for name, r in held.items()} == {"vanilla/seed=0": "done",
                                                               "vanilla/seed=1": "done"}
    # seed 0's entry is still the one of the sweep that finished it
    assert held["vanilla/seed=0"]["seconds"] == 3600.0
    # Another result under an archived name is refused whole: none of its files is written.
    third = make_sweep(tmp_path / "machine3", {"vanilla/seed=1": ev(0.55, 0.2)}, metrics="9.0")
    (third / "vanilla/seed=1/eval_test.json").write_text(json.dumps(ev(0.70, 0.2)))
    with pytest.raises(archive.ArchiveError, match=r"vanilla/seed=1/eval_test.json"):
        archive.archive(third, out)
    assert json.loads((out / "vanilla/seed=1/eval_test.json").read_text())["miou"] == 0.55
    assert "1.0" in (out / "vanilla/seed=1/metrics.jsonl").read_text()  # copied before it
    # So is another experiment under that name, even with the same scores.
    fourth = make_sweep(tmp_path / "machine4", {"vanilla/seed=1": ev(0.55, 0.2)},
                        **{"train.lr": 0.5})
    with pytest.raises(archive.ArchiveError, match=r"train.lr"):
        archive.archive(fourth, out)
    assert archive.main([str(tmp_path / "nowhere"), str(out)]) == 2
    with pytest.raises(archive.ArchiveError, match="another folder"):
        archive.archive(second, second)


def test_workers_archiving_into_one_folder_at_once(tmp_path):
    sweeps = [make_sweep(tmp_path / f"w{i}", {f"row{i}/seed={s}": ev(0.5 + i / 10, 0.1)
                                               for s in range(4)}) for i in range(2)]
    out, errors = tmp_path / "kept", []

    def work(sweep: Path) -> None:
        try:
            for _ in range(5):
                archive.archive(sweep, out)
        except Exception as e:  # noqa: BLE001  (the test reports any failure below)
            errors.append(e)

    threads = [threading.Thread(target=work, args=(s,)) for s in sweeps]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    record = json.loads((out / "sweep.json").read_text())
    assert sorted(r["state"] for r in record["runs"]) == ["done"] * 8
    assert not list(out.rglob("*.tmp"))


def _paired(per_seed: dict[int, float]) -> dict:
    return {"baseline": "vanilla", "metrics": ["miou"],
            "rows": {"DCRM": {"miou": {"per_seed": per_seed,
                                       **stats.t_interval(list(per_seed.values()))}}}}


def test_merge_earlier_equals_the_intervals_over_all_seeds():
    whole = _paired({0: 1.0, 1: -0.5, 2: 2.0, 3: 0.25})
    now = _paired({0: 1.0, 3: 0.25})
    earlier = json.loads(json.dumps(_paired({0: 1.0, 1: -0.5, 2: 2.0})))  # str keys, as on disk
    merged = stats.merge_earlier(now, earlier, "old/paired.json")
    got, want = merged["rows"]["DCRM"]["miou"], whole["rows"]["DCRM"]["miou"]
    assert list(got["per_seed"]) == [0, 1, 2, 3]
    for key in ("mean", "sd", "lo", "hi", "n"):
        assert math.isclose(got[key], want[key])
    assert merged["earlier_seeds"] == {"DCRM": {"old/paired.json": [1, 2]}}
    assert merged["checked_seeds"] == {"DCRM": {"old/paired.json": [0]}}
    text = stats.to_markdown(merged)
    assert "seed(s) 1, 2 from old/paired.json" in text and "seed(s) 0 in both agree" in text
    # A second file adds its own seeds; each source keeps the seeds it gave.
    again = stats.merge_earlier(merged, _paired({4: 0.5}), "older.json")
    assert again["earlier_seeds"] == {"DCRM": {"old/paired.json": [1, 2], "older.json": [4]}}
    assert again["rows"]["DCRM"]["miou"]["n"] == 5
    assert "nothing checks" in stats.to_markdown(again)


def test_merge_earlier_keeps_to_this_files_metrics():
    earlier = _paired({1: 0.5})
    earlier["metrics"].append("Grass")
    earlier["rows"]["DCRM"]["Grass"] = {"per_seed": {1: 3.0}, **stats.t_interval([3.0])}
    merged = stats.merge_earlier(_paired({0: 1.0}), earlier, "old.json")
    assert merged["metrics"] == ["miou"] and list(merged["rows"]["DCRM"]) == ["miou"]


def test_merge_earlier_refuses_another_study():
    with pytest.raises(ValueError, match=r"old.json: row 'DCRM', miou, seed 0"):
        stats.merge_earlier(_paired({0: 1.0, 3: 0.2}), _paired({0: 1.5, 1: 0.0}), "old.json")
    other = {**_paired({1: 0.0}), "baseline": "static"}
    with pytest.raises(ValueError, match="baseline 'static'"):
        stats.merge_earlier(_paired({0: 1.0}), other, "old.json")
    val = {**_paired({1: 0.0}), "result_file": "eval.json"}
    with pytest.raises(ValueError, match="eval.json, not of eval_test.json"):
        stats.merge_earlier({**_paired({0: 1.0}), "result_file": "eval_test.json"}, val, "v.json")


def test_stats_cli_with_earlier_pairs(tmp_path):
    sweep = make_sweep(tmp_path / "s", {"vanilla/seed=3": ev(0.50, 0.1),
                                        "DCRM/seed=3": ev(0.51, 0.1)})
    earlier = tmp_path / "paired_test.json"
    earlier.write_text(json.dumps(_paired({1: -0.5, 2: 2.0})))
    assert stats.main([str(sweep), "--split", "test", "--metrics", "miou",
                       "--earlier", str(earlier)]) == 0
    out = json.loads((sweep / "paired_test.json").read_text())["rows"]["DCRM"]["miou"]
    assert out["n"] == 3 and sorted(out["per_seed"]) == ["1", "2", "3"]
    assert math.isclose(out["per_seed"]["3"], 1.0)


def test_stats_refuses_pairs_whose_rows_trained_on_different_code(tmp_path):
    sweep = make_sweep(tmp_path / "s", {f"{row}/seed={s}": ev(0.5 + 0.01 * (row == "DCRM"), 0.1)
                                        for row in ("vanilla", "DCRM") for s in (0, 1, 2)})
    a, b = ({"version": "0.1.0", "commit": c * 40, "modified": False} for c in "ab")
    meta = json.loads((sweep / "sweep.json").read_text())
    codes = {"vanilla/seed=0": [a], "DCRM/seed=0": [a], "vanilla/seed=1": [a],
             "DCRM/seed=1": [a, b]}  # seed 2 recorded none (runs from before the record)
    for entry in meta["runs"]:  # seed 0 through sweep.json, seed 1 through each run.json
        if entry["name"] in codes and entry["name"].endswith("0"):
            entry["code"] = codes[entry["name"]]
        elif entry["name"] in codes:
            (sweep / entry["name"] / "run.json").write_text(
                json.dumps({"code": codes[entry["name"]]}))
    (sweep / "sweep.json").write_text(json.dumps(meta))

    with pytest.raises(SystemExit, match=r"seed 1 trained on aaaaaaaaaaaa then bbbbbbbbbbbb, "
                                         r"'vanilla' on aaaaaaaaaaaa \("):
        stats.main([str(sweep), "--metrics", "miou"])
    assert not (sweep / "paired.json").exists()
    assert stats.main([str(sweep), "--metrics", "miou", "--allow-mixed-code"]) == 0
    check = json.loads((sweep / "paired.json").read_text())["code"]["DCRM"]
    assert check["same"] == [0] and list(check["different"]) == ["1"] and check["unknown"] == [2]
    text = (sweep / "paired.md").read_text()
    assert "seed(s) 0 on the same commit; seed 1 on different code" in text
    assert "seed(s) 2 not checkable" in text


def test_same_code_tells_only_what_the_records_show():
    a = {"version": "0.1.0", "commit": "a" * 40, "modified": False}
    assert stats.same_code([a], [dict(a)]) is True
    assert stats.same_code([a], [{**a, "commit": "b" * 40}]) is False
    assert stats.same_code([a], [{**a, "modified": True}]) is None  # same commit, edits unknown
    assert stats.same_code([{"version": "0.1.0"}], [{"version": "0.1.0"}]) is None
    assert stats.same_code([{"version": "0.1.0"}], [{"version": "0.2.0"}]) is False
    assert stats._commits([a, {"version": "0.2.0", "modified": True}]) == (
        "aaaaaaaaaaaa then version 0.2.0 (modified)")
    assert stats.same_code(None, [a]) is None
