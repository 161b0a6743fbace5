"""Segment images and videos: ``python -m sfs_jax.predict --workdir DIR INPUT … --out DIR``.

``INPUT``: image files, folders (their images and videos, not recursive), globs (``'data/*.jpg'``,
quoted) or video files (.mp4, .avi, …). Options: ``--checkpoint best|last|STEP``,
``--export FILE.jaxexport`` (instead of ``--workdir``), ``--policy FILE`` (traversability policy,
default ``configs/traversability.yaml``), ``--resize H W`` (run the network at H×W), ``--alpha``,
``--bands``, ``--save-ids``, ``--save-codes``, ``--overlay-format png|jpg``; ``--bench H W
[--runs N]`` times the predictor on a synthetic frame.

Writes under ``--out``:

* ``masks/NAME.png``: colour-coded classes;
* ``overlays/NAME.png`` (``.jpg`` with ``--overlay-format jpg``): the mask on the frame, with a
  legend of the classes in view and their share below it;
* ``traversability/NAME.png``: the map in red (not traversable), amber (caution), green
  (traversable) and dark grey (unknown), with a key of the levels and their share below it;
* ``codes/NAME.png`` (``--save-codes``): the raw map, one grey value per pixel: 0 not
  traversable, 1 caution, 2 traversable, 255 unknown; ``ids/NAME.png`` (``--save-ids``): the
  raw class ids;
* ``videos/NAME_overlay.mp4`` (per video), ``summaries.json`` (the traversability summary of
  every image, a list per video) and ``report.json`` (``inputs`` counts every input given,
  missing and unreadable ones included: ``inputs = succeeded + failed``; ``outputs`` names the
  folders and formats written and the traversability key, code → level and colour).

It prints the achieved FPS (model time and end to end). Unreadable inputs are reported and
skipped; the command then ends with exit code 1 after listing them.
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sfs_jax import files, viz
from sfs_jax.deploy import traversability as trav
from sfs_jax.deploy import video as video_lib
from sfs_jax.deploy.predictor import Predictor


def _has_glob(text: str) -> bool:
    return any(ch in text for ch in "*?[")


def collect_inputs(specs: Sequence[str]) -> tuple[list[Path], list[tuple[str, str]]]:
    """Expand INPUT arguments into files; ``(files, [(spec, why it gave none)])``."""
    found: list[Path] = []
    failures: list[tuple[str, str]] = []
    for spec in specs:
        path = Path(spec)
        if _has_glob(spec) and not path.exists():
            matches = [Path(m) for m in sorted(glob.glob(spec, recursive=True))]
            matches = [m for m in matches if m.is_file()]
            if not matches:
                failures.append((spec, "no file matches this pattern"))
            found.extend(matches)
        elif path.is_dir():
            inside = [p for p in sorted(path.iterdir())
                      if p.is_file() and (video_lib.is_image(p) or video_lib.is_video(p))]
            if not inside:
                failures.append((spec, "folder holds no image or video"))
            found.extend(inside)
        elif path.is_file():
            found.append(path)
        else:
            failures.append((spec, "not found"))
    unique = list(dict.fromkeys(found))
    return unique, failures


def output_names(paths: Sequence[Path]) -> list[str]:
    """File stems, made unique (``a``, ``a_1``, …) when two inputs share one."""
    names: list[str] = []
    used: set[str] = set()
    for p in paths:
        name, k = p.stem, 0
        while name in used:
            k += 1
            name = f"{p.stem}_{k}"
        used.add(name)
        names.append(name)
    return names


class Timer:
    """Accumulates the model's time and the frames it served."""

    def __init__(self) -> None:
        self.model_s = 0.0
        self.compile_s = 0.0
        self.frames = 0

    def predict(self, predictor: Predictor, frame_bgr: np.ndarray, resize: Any) -> np.ndarray:
        shape = (1, *frame_bgr.shape)
        if not any(k[0] == shape for k in predictor.cache_keys):
            t = time.perf_counter()
            predictor.compile(shape, frame_bgr.dtype, color="bgr", resize_to=resize)
            self.compile_s += time.perf_counter() - t
        t = time.perf_counter()
        ids = predictor.predict(frame_bgr, color="bgr", resize_to=resize)
        self.model_s += time.perf_counter() - t
        self.frames += 1
        return ids


def _render(frame_bgr: np.ndarray, ids: np.ndarray, tmap: np.ndarray, table: Any,
            alpha: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mask, overlay (with a legend of the classes in view below it) and traversability view
    (with its key below it)."""
    rgb = frame_bgr[..., ::-1]
    over = viz.with_legend(viz.overlay(rgb, ids, table.colors, alpha), ids, table.names,
                           table.colors)
    return viz.colorize(ids, table.colors), over, trav.render_with_key(tmap)


def process_image(predictor: Predictor, timer: Timer, path: Path, name: str, out: Path,
                  args: argparse.Namespace) -> dict[str, Any]:
    frame = video_lib.read_image(path, color="bgr")
    ids = timer.predict(predictor, frame, args.resize)
    tmap = predictor.traversability(ids)
    mask, over, tview = _render(frame, ids, tmap, predictor.class_table, args.alpha)
    video_lib.write_image(out / "masks" / f"{name}.png", mask)
    video_lib.write_image(out / "overlays" / f"{name}.{args.overlay_format}", over)
    video_lib.write_image(out / "traversability" / f"{name}.png", tview)
    if args.save_codes:
        video_lib.write_image(out / "codes" / f"{name}.png", tmap)
    if args.save_ids:
        video_lib.write_image(out / "ids" / f"{name}.png", ids)
    return trav.summarize(tmap, bands=args.bands)


def outputs(args: argparse.Namespace) -> dict[str, Any]:
    """What ``report.json`` says about the pictures: folder → format, and the map's key."""
    written = {"masks": "png", "overlays": args.overlay_format, "traversability": "png"}
    written.update({"codes": "png"} if args.save_codes else {})
    written.update({"ids": "png"} if args.save_ids else {})
    return {**written, "traversability_key": trav.key()}


def process_video(predictor: Predictor, timer: Timer, path: Path, name: str, out: Path,
                  args: argparse.Namespace, bar: tqdm) -> list[dict[str, Any]]:
    info = video_lib.video_info(path)
    summaries = []
    target = out / "videos" / f"{name}_overlay.mp4"
    with video_lib.VideoWriter(target, info.fps) as writer:
        for frame in video_lib.iter_frames(path, color="bgr"):
            ids = timer.predict(predictor, frame, args.resize)
            tmap = predictor.traversability(ids)
            writer.write(viz.overlay(frame[..., ::-1], ids, predictor.class_table.colors,
                                     args.alpha))
            summaries.append(trav.summarize(tmap, bands=args.bands))
            bar.update(1)
    return summaries


def _frame_total(paths: Sequence[Path]) -> int:
    total = 0
    for p in paths:
        if video_lib.is_video(p):
            with contextlib.suppress(video_lib.MediaError):  # reported when processed
                total += max(0, video_lib.video_info(p).frame_count)
        else:
            total += 1
    return total


def run_inputs(predictor: Predictor, paths: Sequence[Path], out: Path,
               args: argparse.Namespace) -> tuple[dict[str, Any], list[tuple[str, str]], Timer,
                                                  float]:
    """Process every input; a failing one is recorded and the rest go on."""
    summaries: dict[str, Any] = {}
    failures: list[tuple[str, str]] = []
    timer = Timer()
    start = time.perf_counter()
    with tqdm(total=_frame_total(paths), unit="frame", desc="predict", dynamic_ncols=True,
              disable=args.quiet) as bar:
        for path, name in zip(paths, output_names(paths), strict=True):
            try:
                if video_lib.is_video(path):
                    summaries[path.name] = process_video(predictor, timer, path, name, out,
                                                         args, bar)
                else:
                    summaries[path.name] = process_image(predictor, timer, path, name, out, args)
                    bar.update(1)
            except (video_lib.MediaError, OSError, ValueError) as e:
                failures.append((str(path), str(e)))
                bar.write(f"skipped {path}: {e}")
            bar.set_postfix(model_fps=f"{timer.frames / max(timer.model_s, 1e-9):.1f}")
    wall = time.perf_counter() - start - timer.compile_s
    return summaries, failures, timer, wall


def _round(obj: Any) -> Any:
    if isinstance(obj, float):
        return round(obj, 4)
    if isinstance(obj, dict):
        return {k: _round(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_round(v) for v in obj]
    return obj


def bench(predictor: Predictor, height: int, width: int, runs: int, resize: Any) -> dict[str, Any]:
    """Latency of ``predict`` on one synthetic BGR frame (compiled first, timed after warm-up)."""
    from sfs_jax.deploy.artifact import sample_images
    from sfs_jax.timing import time_calls

    frame = np.ascontiguousarray(sample_images(height, width, 1)[0][..., ::-1])
    t = time.perf_counter()
    predictor.compile((1, height, width, 3), np.uint8, color="bgr", resize_to=resize)
    compile_s = time.perf_counter() - t
    stats = time_calls(lambda: predictor.predict(frame, color="bgr",
                                                            resize_to=resize), runs)
    return {"model": (predictor.info.get("model") or {}).get("name", "export"),
            "dcrm": bool(((predictor.info.get("model") or {}).get("dcrm") or {})
                         .get("enabled", False)),
            "height": height, "width": width, "batch": 1, **stats,
            "fps": 1e3 / stats["latency_ms"], "compile_s": compile_s,
            "resize_to": predictor.resize_to if resize is None else list(resize)}


def make_report(paths: Sequence[Path], not_found: Sequence[tuple[str, str]],
                failed: Sequence[tuple[str, str]], timer: Timer, wall: float,
                policy: str, written: dict[str, Any] | None = None) -> dict[str, Any]:
    """``report.json``: every input given counts (``inputs`` = ``succeeded`` + ``failed``): the
    files found, plus each argument that gave none (missing file, empty folder, glob without
    match); ``failures`` names each failed input and why."""
    failures = [*not_found, *failed]
    return {
        "inputs": len(paths) + len(not_found), "succeeded": len(paths) - len(failed),
        "failed": len(failures), "frames": timer.frames,
        "model_fps": timer.frames / timer.model_s if timer.model_s else None,
        "end_to_end_fps": timer.frames / wall if timer.frames and wall > 0 else None,
        "compile_s": timer.compile_s, "policy": policy, "outputs": written or {},
        "failures": [{"input": p, "error": why} for p, why in failures],
    }


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m sfs_jax.predict",
                                description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("inputs", nargs="*", metavar="INPUT", help="images, folders, globs, videos")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--workdir", help="training workdir (config.json, checkpoints/)")
    src.add_argument("--export", help="a .jaxexport artefact (with its .json sidecar)")
    p.add_argument("--out", help="output folder (required unless --bench)")
    p.add_argument("--checkpoint", default="best", help="best | last | STEP")
    p.add_argument("--policy", default=None, help="traversability policy (YAML/JSON)")
    p.add_argument("--resize", nargs=2, type=int, metavar=("H", "W"), default=None,
                   help="run the network at H×W (default: the run's eval size, else as is)")
    p.add_argument("--alpha", type=float, default=0.5, help="overlay opacity")
    p.add_argument("--bands", type=int, default=8, help="column bands of the summaries")
    p.add_argument("--save-ids", action="store_true", help="also write raw class-id PNGs")
    p.add_argument("--save-codes", action="store_true",
                   help="also write the raw traversability codes (0 not traversable, "
                        "1 caution, 2 traversable, 255 unknown) as grey PNGs under codes/")
    p.add_argument("--overlay-format", choices=("png", "jpg"), default="png",
                   help="file format of overlays/ (default png, lossless)")
    p.add_argument("--bench", nargs=2, type=int, metavar=("H", "W"), default=None,
                   help="time the predictor on an H×W synthetic frame and exit")
    p.add_argument("--runs", type=int, default=10, help="timed calls of --bench")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(list(argv))
    if args.bench is None and (not args.inputs or not args.out):
        p.error("INPUT and --out are required (unless --bench H W)")
    return args


def load_predictor(args: argparse.Namespace) -> Predictor:
    if args.export:
        return Predictor.from_export(args.export, policy=args.policy)
    return Predictor.from_workdir(args.workdir, args.checkpoint, policy=args.policy)


@files.one_line_errors
def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        predictor = load_predictor(args)
    except Exception as e:  # noqa: BLE001 - a bad workdir/export/policy: one line, exit 1
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    if args.bench is not None:
        print(json.dumps(bench(predictor, *args.bench, runs=args.runs, resize=args.resize)))
        return 0
    out = Path(args.out)
    paths, failures = collect_inputs(args.inputs)
    summaries, more, timer, wall = run_inputs(predictor, paths, out, args)
    report = make_report(paths, failures, more, timer, wall, predictor.policy.source,
                         outputs(args))
    failures += more
    out.mkdir(parents=True, exist_ok=True)
    files.write_json_atomic(out / "summaries.json", _round(summaries))
    files.write_json_atomic(out / "report.json", report)
    if timer.frames:
        print(f"{timer.frames} frame(s): {report['model_fps']:.2f} FPS model, "
              f"{report['end_to_end_fps']:.2f} FPS end to end (compile {timer.compile_s:.1f} s)")
    if failures:
        print(f"failed ({len(failures)}):", file=sys.stderr)
        for p, why in failures:
            print(f"  {p}: {why}", file=sys.stderr)
    print(json.dumps({k: report[k] for k in ("inputs", "succeeded", "failed", "frames", "model_fps",
                                             "end_to_end_fps")}))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
