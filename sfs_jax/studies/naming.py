"""Run names of a sweep: short, unique, filesystem-safe folder names from override keys."""

from __future__ import annotations

import hashlib
import re
from collections.abc import Mapping, Sequence
from typing import Any

# Last key components too generic to name a run alone ("enabled" of what? "name" of what?).
GENERIC_COMPONENTS = frozenset({"enabled", "name"})
MAX_NAME = 120
_UNSAFE = re.compile(r"[^A-Za-z0-9._=,+\-]")


def abbreviations(keys: Sequence[str]) -> dict[str, str]:
    """Each dotted key → its shortest unambiguous suffix (usually the last component).

    ``train.lr`` → ``lr``; ``model.dcrm.enabled`` → ``dcrm.enabled`` and ``model.name`` →
    ``model.name`` (a bare 'enabled' or 'name' says nothing); two keys ending alike keep as many
    components as it takes to tell them apart.
    """
    keys = list(dict.fromkeys(keys))
    out = {}
    for key in keys:
        parts = key.split(".")
        for n in range(1, len(parts) + 1):
            suffix = ".".join(parts[-n:])
            if n == 1 and parts[-1] in GENERIC_COMPONENTS and len(parts) > 1:
                continue
            clash = any(other != key and (other == suffix or other.endswith("." + suffix))
                        for other in keys)
            if not clash:
                out[key] = suffix
                break
        else:
            out[key] = key
    return out


def format_value(value: Any) -> str:
    """A readable, deterministic text for an override value (floats at full precision)."""
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "x".join(format_value(v) for v in value)
    if isinstance(value, Mapping):
        return "+".join(f"{k}-{format_value(v)}" for k, v in value.items())
    return str(value)


def safe_name(text: str) -> str:
    """Keep ``[A-Za-z0-9._=,+-]``; anything else (slashes, spaces, quotes) becomes ``_``."""
    text = _UNSAFE.sub("_", text)
    if text.startswith("."):
        text = "_" + text[1:]
    return text or "_"


def short_name(text: str) -> str:
    """Names longer than ``MAX_NAME`` keep their start and gain a digest, to stay unique."""
    if len(text) <= MAX_NAME:
        return text
    digest = hashlib.sha1(text.encode()).hexdigest()[:10]
    return f"{text[: MAX_NAME - 11]}~{digest}"
