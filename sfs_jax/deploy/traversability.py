"""Where may the robot drive? Class ids → a traversability map, per-band summaries, a rendering.

The policy is data, not code: a mapping ``{"traversable": [class names], "caution": [...],
"not_traversable": [...]}`` (``configs/traversability.yaml`` holds the paper's delivery-robot
example), so a different robot (one that must not climb any curb, one that avoids grass) changes a
file, not the model. Class names are matched ignoring case, spaces, hyphens and underscores.

Map values (uint8): ``0`` not traversable, ``1`` caution, ``2`` traversable, ``255`` unknown
(ignored pixels, ids outside the table, classes the policy does not list). :func:`key` gives the
codes with their names and rendering colours (``predict`` writes it into ``report.json``);
:func:`render_with_key` draws a map with that key below it.

:func:`summarize` reduces a map to what a local planner needs each frame: the traversable (and
caution) fraction in a few column bands of the lower part of the image, where the ground right in
front of the robot is.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sfs_jax.classes import IGNORE, ClassTable
from sfs_jax.files import read_json_or_yaml

NOT_TRAVERSABLE, CAUTION, TRAVERSABLE, UNKNOWN = 0, 1, 2, 255
LEVELS = ("not_traversable", "caution", "traversable")  # index = map value
#: RGB colours of the rendering: red, amber, green; unknown pixels are drawn dark grey.
COLORS = np.array([(220, 40, 40), (250, 180, 0), (40, 180, 70)], np.uint8)
UNKNOWN_COLOR = (64, 64, 64)

DEFAULT_POLICY_FILE = Path(__file__).resolve().parents[2] / "configs" / "traversability.yaml"
# The same policy as configs/traversability.yaml (a test keeps the two equal), so an installed
# package without the configs/ folder still has its default.
_BUILTIN_DEFAULT = {
    "traversable": ["Sidewalk", "Crosswalk", "Braille block", "Indoor floor",
                    "Pedestrian priority road", "Cement road", "Traversable curb"],
    "caution": ["Grass"],
    "not_traversable": ["Non-traversable", "Asphalt road", "Non-traversable curb"],
}


def normalize_name(name: str) -> str:
    """``'Braille-block'``, ``'braille_block'``, ``' Braille  Block'`` → ``'braille block'``."""
    return re.sub(r"[\s_\-]+", " ", str(name).strip().lower())


@dataclass(frozen=True)
class Policy:
    """Class names per traversability level; ``source`` (a file name) is named in errors."""

    traversable: tuple[str, ...] = ()
    caution: tuple[str, ...] = ()
    not_traversable: tuple[str, ...] = ()
    source: str = "traversability policy"

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "traversability policy") -> Policy:
        if not isinstance(data, Mapping):
            raise ValueError(f"{source}: expected a mapping with keys {list(LEVELS)}, "
                             f"got {type(data).__name__}")
        unknown = sorted(set(data) - set(LEVELS))
        if unknown:
            raise ValueError(f"{source}: unknown key(s) {unknown} (known: {list(LEVELS)})")
        lists: dict[str, tuple[str, ...]] = {}
        for level in LEVELS:
            names = data.get(level) or []
            if isinstance(names, str) or not isinstance(names, Sequence) or not all(
                    isinstance(n, str) and n.strip() for n in names):
                raise ValueError(f"{source}: '{level}' must be a list of class names, "
                                 f"got {names!r}")
            lists[level] = tuple(names)
        seen: dict[str, str] = {}
        for level in LEVELS:
            for name in lists[level]:
                key = normalize_name(name)
                if key in seen:
                    raise ValueError(f"{source}: class '{name}' is listed under both "
                                     f"'{seen[key]}' and '{level}'")
                seen[key] = level
        return cls(**lists, source=source)

    def to_dict(self) -> dict[str, list[str]]:
        return {level: list(getattr(self, level)) for level in LEVELS}

    def lut(self, table: ClassTable) -> np.ndarray:
        """A 256-entry uint8 lookup table id → level, checked against ``table``'s names."""
        index = {normalize_name(n): i for i, n in enumerate(table.names)}
        missing = [n for level in LEVELS for n in getattr(self, level)
                   if normalize_name(n) not in index]
        if missing:
            raise ValueError(f"{self.source}: class name(s) {missing} are not in class table "
                             f"'{table.name}' ({table.names})")
        lut = np.full(256, UNKNOWN, np.uint8)
        for value, level in enumerate(LEVELS):
            for name in getattr(self, level):
                lut[index[normalize_name(name)]] = value
        lut[IGNORE] = UNKNOWN
        return lut

    def unlisted(self, table: ClassTable) -> list[str]:
        """Classes of ``table`` the policy does not mention (they map to unknown)."""
        listed = {normalize_name(n) for level in LEVELS for n in getattr(self, level)}
        return [n for n in table.names if normalize_name(n) not in listed]


def load_policy(path: str | Path) -> Policy:
    """Read a policy from YAML or JSON; errors name the file."""
    path = Path(path)
    data = read_json_or_yaml(path, "traversability policy")
    return Policy.from_dict(data, source=f"traversability policy {path}")


def default_policy() -> Policy:
    """``configs/traversability.yaml`` when the repository is at hand, else the same built in."""
    if DEFAULT_POLICY_FILE.is_file():
        return load_policy(DEFAULT_POLICY_FILE)
    return Policy.from_dict(_BUILTIN_DEFAULT, source="built-in default traversability policy")


def policy_from_table(table: ClassTable) -> Policy:
    """Two-level policy from the table's own ``traversable`` flags (no caution class)."""
    names = table.names
    flags = table.traversable
    return Policy(traversable=tuple(n for n, t in zip(names, flags, strict=True) if t),
                  not_traversable=tuple(n for n, t in zip(names, flags, strict=True) if not t),
                  source=f"traversable flags of class table '{table.name}'")


def resolve_policy(spec: Policy | Mapping[str, Any] | str | Path | None,
                   table: ClassTable) -> Policy:
    """A policy for ``table``: ``None`` → the default policy when the table has all its classes
    (the SFS table), else the table's own flags; a mapping, a file path or a :class:`Policy`
    as given. The result is validated against the table."""
    if spec is None:
        policy = default_policy()
        try:
            policy.lut(table)
        except ValueError:
            policy = policy_from_table(table)
    elif isinstance(spec, Policy):
        policy = spec
    elif isinstance(spec, Mapping):
        policy = Policy.from_dict(spec)
    else:
        policy = load_policy(spec)
    policy.lut(table)
    return policy


def traversability_map(ids: Any, table: ClassTable,
                       policy: Policy | Mapping[str, Any] | str | Path | None = None) -> np.ndarray:
    """Class ids (any shape, any integer dtype) → uint8 map of the same shape (see module doc)."""
    lut = resolve_policy(policy, table).lut(table)
    ids = np.asarray(ids)
    if not np.issubdtype(ids.dtype, np.integer):
        raise TypeError(f"traversability_map expects integer class ids, got {ids.dtype}")
    inside = (ids >= 0) & (ids < len(table))
    return lut[np.where(inside, ids, IGNORE).astype(np.intp)]


def band_edges(width: int, bands: int) -> np.ndarray:
    """``bands + 1`` column boundaries splitting ``width`` into near-equal bands."""
    if not 1 <= bands <= width:
        raise ValueError(f"bands must be in 1..{width} (the image width), got {bands}")
    return np.rint(np.linspace(0, width, bands + 1)).astype(int)


def summarize(tmap: np.ndarray, bands: int = 8, lower_fraction: float = 0.5) -> dict[str, Any]:
    """Per column band of the lower ``lower_fraction`` of the rows: the fraction of its pixels
    at each level (they sum to 1 per band, unknown included), plus the whole region's fractions.

    ``best_band`` is the band with the largest traversable fraction (ties: the one nearest the
    centre, i.e. straight ahead). Plain Python numbers, ready for JSON.
    """
    tmap = np.asarray(tmap)
    if tmap.ndim != 2:
        raise ValueError(f"summarize expects one H×W map, got shape {tmap.shape}")
    if not 0.0 < lower_fraction <= 1.0:
        raise ValueError(f"lower_fraction must be in (0, 1], got {lower_fraction}")
    h, w = tmap.shape
    top = h - max(1, int(round(h * lower_fraction)))
    region = tmap[top:]
    edges = band_edges(w, bands)
    out: dict[str, Any] = {"rows": [int(top), int(h)], "columns": edges.tolist()}
    keys = {**{name: value for value, name in enumerate(LEVELS)}, "unknown": UNKNOWN}
    for name in keys:
        out[name] = []
    for b in range(bands):
        band = region[:, edges[b]:edges[b + 1]]
        for name, value in keys.items():
            out[name].append(float(np.mean(band == value)))
    out["overall"] = {name: float(np.mean(region == value)) for name, value in keys.items()}
    trav = np.asarray(out["traversable"])
    centre = (bands - 1) / 2.0
    best = [i for i in range(bands) if trav[i] == trav.max()]
    out["best_band"] = int(min(best, key=lambda i: (abs(i - centre), i)))
    return out


def render(tmap: np.ndarray) -> np.ndarray:
    """Traversability map → RGB uint8 (red / amber / green, unknown dark grey)."""
    palette = np.zeros((256, 3), np.uint8)
    palette[:] = UNKNOWN_COLOR
    palette[: len(COLORS)] = COLORS
    return palette[np.asarray(tmap, np.uint8)]


def key() -> dict[str, dict[str, Any]]:
    """``{code: {'level', 'color'}}`` of every map value, as written beside the pictures."""
    out = {str(v): {"level": name, "color": [int(c) for c in COLORS[v]]}
           for v, name in enumerate(LEVELS)}
    out[str(UNKNOWN)] = {"level": "unknown", "color": list(UNKNOWN_COLOR)}
    return out


def render_with_key(tmap: np.ndarray) -> np.ndarray:
    """:func:`render` with a strip below it: every level's colour, name and share of the frame,
    and the unknown pixels' when there are any."""
    from sfs_jax import viz

    names = [level.replace("_", " ") for level in LEVELS]
    return viz.with_legend(render(tmap), tmap, names, COLORS, every=True, ignore=UNKNOWN,
                           ignore_name="unknown", ignore_rgb=UNKNOWN_COLOR)


def overlay(image: np.ndarray, tmap: np.ndarray, alpha: float = 0.45) -> np.ndarray:
    """Blend the rendering onto an RGB uint8 frame; unknown pixels keep the frame."""
    from sfs_jax import viz

    return viz.overlay(image, tmap, COLORS, alpha=alpha, ignore=UNKNOWN)
