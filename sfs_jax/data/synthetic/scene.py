"""Scene descriptions: the class ids the renderer paints and the ground regions and box faces
(world coordinates in metres: X right, Y up, Z forward; camera at Z = 0)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

NONTRAV, ASPHALT, CROSSWALK, SIDEWALK, INDOOR, BRAILLE, PEDROAD, GRASS, CEMENT = range(9)


TRAV_CURB, NONTRAV_CURB = 9, 10


CURB = NONTRAV_CURB  # curbs are rendered as one class, then split by the braille-context rule


@dataclass
class Region:
    """A rectangle of the ground plane ``x0 <= X < x1, z0 <= Z < z1`` (later ones paint over)."""

    x0: float
    x1: float
    z0: float
    z1: float
    label: int
    material: Callable[..., np.ndarray]
    params: dict[str, Any]


@dataclass
class Quad:
    """An axis-aligned rectangle ``coord[axis] == pos`` with the other two coordinates in bounds."""

    axis: int
    pos: float
    lo: tuple[float, float]
    hi: tuple[float, float]
    label: int
    material: Callable[..., np.ndarray]
    params: dict[str, Any]
    normal: tuple[float, float, float]


@dataclass
class Scene:
    layout: str
    camera: dict[str, float]
    regions: list[Region] = field(default_factory=list)
    quads: list[Quad] = field(default_factory=list)
    sky: dict[str, Any] = field(default_factory=dict)
    light: dict[str, Any] = field(default_factory=dict)

    def box(self, lo, hi, label, material, params, faces=None):
        """Add the faces of box [lo, hi] that can face the camera (``faces`` limits them)."""
        cam = (self.camera["x"], self.camera["h"], 0.0)
        for axis in range(3):
            others = [a for a in range(3) if a != axis]
            for side, pos in ((-1, lo[axis]), (1, hi[axis])):
                if faces is not None and (axis, side) not in faces:
                    continue
                if (side < 0 and cam[axis] < pos) or (side > 0 and cam[axis] > pos):
                    normal = [0.0, 0.0, 0.0]
                    normal[axis] = float(side)
                    self.quads.append(Quad(axis, pos, (lo[others[0]], lo[others[1]]),
                                           (hi[others[0]], hi[others[1]]), label, material,
                                           dict(params), tuple(normal)))


def _choice(rng: np.random.Generator, items: Sequence[Any]) -> Any:
    return items[int(rng.integers(len(items)))]
