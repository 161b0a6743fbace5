"""File helpers that never leave a half-written result behind (temp file, then rename), and the
one way every command reports a file it could not write: one line, path and reason."""

from __future__ import annotations

import functools
import json
import math
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


class WriteError(OSError):
    """``path`` could not be written; ``str()`` is one line: the path and the system's reason."""

    def __init__(self, path: str | Path, reason: BaseException | str) -> None:
        why = reason if isinstance(reason, str) else os_error_reason(reason)
        super().__init__(getattr(reason, "errno", None), f"cannot write {path}: {why}")
        self.path, self.reason = Path(path), why

    def __str__(self) -> str:
        return str(self.strerror)


def os_error_reason(e: BaseException) -> str:
    """The system's words for an error ('No space left on device'), else its first line."""
    if isinstance(e, OSError) and e.strerror:
        return str(e.strerror)
    text = str(e).strip().splitlines()
    return text[0][:300] if text else type(e).__name__


def error_line(e: OSError) -> str:
    """One line for an ``OSError``: a :class:`WriteError` as it is, others as 'path: reason'."""
    if isinstance(e, WriteError) or not e.filename:
        return str(e).splitlines()[0] if str(e) else type(e).__name__
    return f"{e.filename}: {os_error_reason(e)}"


def one_line_errors(main: Callable[..., int]) -> Callable[..., int]:
    """Wrap a command's ``main``: an ``OSError`` that escapes it (a file that cannot be written or
    read) is one line on stderr and exit status 1, never a traceback."""

    @functools.wraps(main)
    def wrapped(*args: Any, **kwargs: Any) -> int:
        try:
            return main(*args, **kwargs)
        except OSError as e:
            print(f"error: {error_line(e)}", file=sys.stderr)
            return 1

    return wrapped


def find_os_error(e: BaseException) -> OSError | None:
    """The first ``OSError`` in ``e``'s chain of causes (orbax and TensorStore wrap them)."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, OSError):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def json_safe(value: Any) -> Any:
    """NaN/inf are not JSON: absent classes and diverged values become ``null``."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
        return json_safe(value.item())
    return value


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file and a rename; a failure raises
    :class:`WriteError` naming ``path`` and leaves any previous file as it was."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as e:
        raise WriteError(path, e) from e
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError):
            raise WriteError(path, e) from e
        raise
    return path


def write_json_atomic(path: str | Path, obj: Any) -> Path:
    return write_text_atomic(path, json.dumps(json_safe(obj), indent=2, sort_keys=True) + "\n")


def report_json(obj: Any, path: str | Path = "") -> str:
    """Print ``obj`` as JSON (the scripts' stdout report) and, if ``path`` is given, also write
    it there atomically; returns the text."""
    text = json.dumps(json_safe(obj), indent=1)
    if path:
        write_text_atomic(path, text + "\n")
    print(text)
    return text


def append_jsonl(path: str | Path, row: dict) -> None:
    try:
        with open(path, "a") as f:
            f.write(json.dumps(json_safe(row), sort_keys=True) + "\n")
    except OSError as e:
        raise WriteError(path, e) from e


def truncate_jsonl(path: str | Path, max_step: int) -> None:
    """Drop rows logged after ``max_step`` (a resumed run re-logs them)."""
    path = Path(path)
    if not path.is_file():
        return
    keep = [line for line in path.read_text().splitlines()
            if line.strip() and json.loads(line).get("step", 0) <= max_step]
    write_text_atomic(path, "".join(line + "\n" for line in keep))


def read_json(path: str | Path) -> Any | None:
    """A JSON file's value, ``None`` when the file does not exist; bad JSON names the file."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from None


def read_json_or_yaml(path: str | Path, what: str) -> Any:
    """Parse a ``.yaml``/``.yml`` or JSON file; a missing or unparsable file is one error naming
    ``what`` and the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} file not found: {path}")
    try:
        text = path.read_text()
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            return yaml.safe_load(text)
        return json.loads(text)
    except Exception as e:  # noqa: BLE001 - any parse error becomes one message naming the file
        raise ValueError(f"{what} {path}: cannot parse: {e}") from e
