"""Procedural street-floor scenes seen from a low robot camera, deterministic in (seed, index).

Why: the library must train and be tested without downloading anything, and the paper's hard
case has to be present in the data: the two curb classes look the same and differ only by their
surroundings. Each scene is ray-cast from a pinhole camera 0.45-0.9 m above a flat street:
the ground plane carries the floor classes (asphalt, crosswalk, block sidewalk, braille blocks,
grass, cement road, indoor tiles, pedestrian-priority road), axis-aligned boxes make buildings,
parked cars, trees, poles and curbs (all non-traversable apart from the curbs). Textures are
functions of world coordinates, so perspective converges them to the horizon at any resolution.

Curbs: every curb surface of a scene uses one texture generator with one set of parameters, so
both curb classes have the same local appearance. Tactile (braille) paving is laid beside lowered
curbs at crossings and nowhere else; the label follows the rule a robot could apply: a curb pixel
within ``context_radius(width)`` pixels of a braille-block pixel is a traversable curb, every other
curb pixel a non-traversable curb. So a traversable curb always has braille blocks near it and a
non-traversable curb never does: only context separates them.

Three layouts: 'street' (looking along a street with crosswalk and curb ramps), 'crossing'
(standing on a sidewalk facing a crossing) and 'doorway' (leaving a lobby towards a crossing).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from sfs_jax.classes import SFS_CLASSES, ClassTable

NONTRAV, ASPHALT, CROSSWALK, SIDEWALK, INDOOR, BRAILLE, PEDROAD, GRASS, CEMENT = range(9)
TRAV_CURB, NONTRAV_CURB = 9, 10
CURB = NONTRAV_CURB  # curbs are rendered as one class, then split by the braille-context rule

SPLIT_OFFSETS = {"train": 0, "val": 1, "test": 2}
CONTEXT_FRACTION = 0.06  # context radius as a fraction of the image width
LAYOUTS = ("street", "crossing", "doorway")
LAYOUT_P = (0.5, 0.35, 0.15)
_FAR = 120.0  # metres; ground beyond is not drawn (the horizon haze is sky)


def context_radius(width: int) -> float:
    """Pixels: a curb pixel this close to a braille-block pixel is a traversable curb."""
    return max(2.0, CONTEXT_FRACTION * width)


# ---------------------------------------------------------------------------------------------
# Hash noise in world coordinates (resolution independent, deterministic)


def _u32(v: np.ndarray) -> np.ndarray:
    return np.floor(v).astype(np.int32).view(np.uint32)


def _hash(i: np.ndarray, j: np.ndarray, salt: int) -> np.ndarray:
    """Uniform [0, 1) per integer cell (i, j) (uint32 arrays)."""
    s = np.uint32((salt * 0x9E3779B1 + 0x7F4A7C15) & 0xFFFFFFFF)
    h = (i * np.uint32(0x8DA6B343)) ^ (j * np.uint32(0xD8163841)) ^ s
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(13)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _cell_hash(u: np.ndarray, v: np.ndarray, cell: float, salt: int) -> np.ndarray:
    return _hash(_u32(u / cell), _u32(v / cell), salt)


def _value_noise(u: np.ndarray, v: np.ndarray, cell: float, salt: int) -> np.ndarray:
    """Smooth noise in [0, 1) with features of size ``cell`` (bilinear over hashed corners)."""
    a, b = u / cell, v / cell
    fa, fb = np.floor(a), np.floor(b)
    ta, tb = a - fa, b - fb
    ta, tb = ta * ta * (3 - 2 * ta), tb * tb * (3 - 2 * tb)
    i, j = fa.astype(np.int32).view(np.uint32), fb.astype(np.int32).view(np.uint32)
    one = np.uint32(1)
    h00, h10 = _hash(i, j, salt), _hash(i + one, j, salt)
    h01, h11 = _hash(i, j + one, salt), _hash(i + one, j + one, salt)
    return ((h00 * (1 - ta) + h10 * ta) * (1 - tb) + (h01 * (1 - ta) + h11 * ta) * tb).astype(
        np.float32)


def _frac(v: np.ndarray) -> np.ndarray:
    return v - np.floor(v)


# ---------------------------------------------------------------------------------------------
# Materials: (x, y, z, params) -> n×3 float RGB. 'axis' = the direction a road/curb runs ('x'|'z').


def _along_across(x, z, p):
    return (z, x) if p.get("axis", "z") == "z" else (x, z)


def _add(rgb: Sequence[float], delta: np.ndarray) -> np.ndarray:
    return np.asarray(rgb, np.float32)[None, :] + delta[:, None]


def _marks(rgb: np.ndarray, x, z, marks) -> np.ndarray:
    for mk in marks:
        along, across = (z, x) if mk["axis"] == "z" else (x, z)
        hit = np.abs(across - mk["pos"]) < mk["half_width"]
        if mk["duty"] < 1:
            hit &= _frac(along / mk["period"]) < mk["duty"]
        if hit.any():
            rgb[hit] = np.asarray(mk["rgb"], np.float32) * (
                0.85 + 0.15 * _cell_hash(x[hit], z[hit], 0.06, 91))[:, None]
    return rgb


def m_asphalt(x, y, z, p):
    fine = (_cell_hash(x, z, 0.035, p["salt"]) - 0.5) * 22
    macro = (_value_noise(x, z, 1.8, p["salt"] + 1) - 0.5) * 14
    return _marks(_add(p["rgb"], fine + macro), x, z, p.get("marks", ()))


def m_crosswalk(x, y, z, p):
    coord = x if p["alternate"] == "x" else z
    stripe = _frac((coord - p["origin"]) / p["period"]) < p["duty"]
    rgb = p["road_fn"](x, y, z, p["road"])
    wear = _value_noise(x, z, 0.25, p["salt"])
    white = _add(p["white"], (_cell_hash(x, z, 0.04, p["salt"] + 2) - 0.5) * 16 - 45 * (wear > 0.8))
    return np.where(stripe[:, None], white, rgb)


def m_blocks(x, y, z, p):
    along, across = _along_across(x, z, p)
    bw, bh, mortar = p["block"][0], p["block"][1], 0.012
    row = np.floor(along / bh)
    shifted = across + 0.5 * bw * (row % 2)
    col = np.floor(shifted / bw)
    edge = (_frac(shifted / bw) * bw < mortar) | (_frac(along / bh) * bh < mortar)
    ci, ri = col.astype(np.int32).view(np.uint32), row.astype(np.int32).view(np.uint32)
    tone = _hash(ci, ri, p["salt"])
    palette = np.asarray(p["palette"], np.float32)
    which = np.minimum((tone * len(palette) * p.get("mix", 1.0)).astype(np.int64),
                       len(palette) - 1) if len(palette) > 1 else np.zeros(len(x), np.int64)
    tint = (_hash(ci, ri, p["salt"] + 1) - 0.5) * 22
    fine = (_cell_hash(x, z, 0.03, p["salt"] + 2) - 0.5) * 14
    rgb = palette[which] + (tint + fine)[:, None]
    rgb[edge] *= 0.72
    return rgb


def m_braille(x, y, z, p):
    along, across = _along_across(x, z, p)
    tile = 0.3
    ta, tc = _frac(along / tile) * tile, _frac(across / tile) * tile
    ti, tj = _u32(along / tile), _u32(across / tile)
    rgb = _add(p["rgb"], (_hash(ti, tj, p["salt"]) - 0.5) * 18
               + (_cell_hash(x, z, 0.02, p["salt"] + 1) - 0.5) * 12)
    if p.get("bars"):
        bump = _frac(tc / 0.075) < 0.45
    else:
        da, dc = _frac(ta / 0.05) - 0.5, _frac(tc / 0.05) - 0.5
        bump = da * da + dc * dc < 0.09
    rgb[bump] *= 1.1
    rgb[(ta < 0.008) | (tc < 0.008)] *= 0.7
    return rgb


def m_grass(x, y, z, p):
    patch = _value_noise(x, z, 0.35, p["salt"])
    blades = _cell_hash(x, z, 0.018, p["salt"] + 1) - 0.5
    rgb = np.asarray(p["rgb"], np.float32)[None, :] * (0.72 + 0.45 * patch)[:, None]
    rgb += blades[:, None] * np.array([18, 34, 14], np.float32)
    bare = _value_noise(x, z, 1.3, p["salt"] + 2) > 0.82
    rgb[bare] = 0.5 * rgb[bare] + 0.5 * np.array([118, 100, 66], np.float32)
    return rgb


def m_cement(x, y, z, p):
    along, across = _along_across(x, z, p)
    fine = (_cell_hash(x, z, 0.03, p["salt"]) - 0.5) * 16
    stain = (_value_noise(x, z, 1.1, p["salt"] + 1) - 0.5) * 22
    rgb = _add(p["rgb"], fine + stain)
    joint = (_frac(along / p["period"]) * p["period"] < 0.025) | (
        np.abs(across - p["center"]) < 0.012)
    rgb[joint] *= 0.62
    return _marks(rgb, x, z, p.get("marks", ()))


def m_indoor(x, y, z, p):
    t = p["tile"]
    i, j = _u32(x / t), _u32(z / t)
    checker = ((np.floor(x / t) + np.floor(z / t)) % 2 == 1) & p["checker"]
    base = np.where(checker[:, None], np.asarray(p["alt"], np.float32)[None],
                    np.asarray(p["rgb"], np.float32)[None])
    gloss = (_value_noise(x, z, 1.6, p["salt"]) - 0.4) * 30
    rgb = base + (gloss + (_hash(i, j, p["salt"] + 1) - 0.5) * 10
                  + (_cell_hash(x, z, 0.02, p["salt"] + 2) - 0.5) * 6)[:, None]
    rgb[(_frac(x / t) * t < 0.008) | (_frac(z / t) * t < 0.008)] *= 0.7
    return rgb


def m_curb(x, y, z, p):
    along, across = _along_across(x, z, p)
    seg = _u32(along / p["segment"])
    tint = (_hash(seg, np.zeros_like(seg), p["salt"]) - 0.5) * 18
    fine = (_cell_hash(along, y + across, 0.025, p["salt"] + 1) - 0.5) * 20
    rgb = _add(p["rgb"], tint + fine)
    rgb[_frac(along / p["segment"]) * p["segment"] < 0.02] *= 0.68
    return rgb


def m_flat(x, y, z, p):
    u = x + z
    return _add(p["rgb"], (_cell_hash(u, y, p.get("cell", 0.05), p["salt"]) - 0.5)
                * p.get("noise", 10))


def m_foliage(x, y, z, p):
    leaves = _value_noise(x + z, y, 0.25, p["salt"])
    spots = _cell_hash(x + z, y, 0.07, p["salt"] + 1)
    return np.asarray(p["rgb"], np.float32)[None] * (0.6 + 0.55 * leaves + 0.25 * (spots - 0.5))[
        :, None]


def m_facade(x, y, z, p):
    along = z if p["axis"] == 0 else x
    fu, fy = _frac(along / p["col"]), _frac(y / p["floor"])
    ci, fi = _u32(along / p["col"]), _u32(y / p["floor"])
    rgb = _add(p["rgb"], (_cell_hash(along, y, 0.08, p["salt"]) - 0.5) * 10)
    win = (fu > 0.22) & (fu < 0.78) & (fy > 0.3) & (fy < 0.78) & (y > p["floor"])
    if p.get("shop"):
        win |= (y > 0.35) & (y < 2.6) & (fu > 0.06) & (fu < 0.94)
    glass = np.asarray(p["glass"], np.float32)[None] * (0.7 + 0.6 * _hash(ci, fi, p["salt"] + 1))[
        :, None]
    rgb[win] = glass[win]
    rgb[y > p["height"] - 0.35] *= 0.8
    return rgb


def m_car(x, y, z, p):
    rgb = _add(p["rgb"], (_cell_hash(x + z, y, 0.1, p["salt"]) - 0.5) * 8)
    win = (y > p["h"] * 0.58) & (y < p["h"] * 0.93)
    rgb[win] = np.asarray(p["glass"], np.float32)
    rgb[y < 0.32] = np.array([34, 34, 36], np.float32)
    return rgb


# ---------------------------------------------------------------------------------------------
# Scene description (world coordinates in metres: X right, Y up, Z forward; camera at Z = 0)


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


_SIDEWALK_PALETTES = (
    ((150, 150, 147),),
    ((158, 88, 76), (128, 126, 124)),
    ((186, 166, 136),),
    ((128, 131, 136), (170, 170, 166)),
    ((162, 112, 92), (186, 160, 128)),
)
_FACADES = ((196, 182, 160), (160, 160, 158), (150, 82, 68), (214, 210, 200), (150, 166, 178),
            (120, 112, 104), (200, 170, 130), (96, 100, 110))
_CARS = ((220, 220, 222), (30, 30, 34), (120, 122, 128), (150, 30, 32), (40, 60, 120),
         (170, 170, 165))
_PEDROADS = ((150, 72, 62), (126, 86, 72), (96, 118, 88), (168, 104, 74))


def _materials(rng: np.random.Generator, salt: int) -> dict[str, dict[str, Any]]:
    """Per-scene texture parameters of every floor material."""
    g = rng.uniform(48, 88)
    cg = rng.uniform(138, 178)
    curb = rng.uniform(140, 198)
    palette = _choice(rng, _SIDEWALK_PALETTES)
    return {
        "asphalt": {"rgb": (g, g + rng.uniform(-2, 2), g + rng.uniform(0, 7)), "salt": salt + 1},
        "pedroad": {"rgb": tuple(np.array(_choice(rng, _PEDROADS)) * rng.uniform(0.85, 1.1)),
                    "salt": salt + 2},
        "cement": {"rgb": (cg, cg - 2, cg - rng.uniform(2, 9)), "salt": salt + 3,
                   "period": rng.uniform(3.5, 5.5)},
        "sidewalk": {"palette": palette, "salt": salt + 4, "mix": rng.uniform(0.8, 1.4),
                     "block": (rng.uniform(0.2, 0.35), rng.uniform(0.1, 0.2))},
        "braille": {"rgb": (rng.uniform(215, 250), rng.uniform(168, 205), rng.uniform(10, 60)),
                    "salt": salt + 5},
        "grass": {"rgb": (rng.uniform(55, 95), rng.uniform(100, 145), rng.uniform(30, 60)),
                  "salt": salt + 6},
        "indoor": {"rgb": tuple(np.full(3, rng.uniform(185, 225)) + rng.uniform(-8, 8, 3)),
                   "alt": tuple(np.full(3, rng.uniform(120, 200))), "checker": rng.random() < 0.3,
                   "tile": rng.uniform(0.4, 0.65), "salt": salt + 7},
        "curb": {"rgb": (curb, curb - rng.uniform(0, 4), curb - rng.uniform(-4, 8)),
                 "segment": rng.uniform(0.8, 1.2), "salt": salt + 8},
        "dirt": {"rgb": (rng.uniform(80, 112), rng.uniform(70, 96), rng.uniform(55, 76)),
                 "noise": 26, "cell": 0.04, "salt": salt + 9},
        "white": {"rgb": (rng.uniform(205, 240),) * 3},
    }


def _road(mats, rng, kind: str, axis: str, center: float, width: float):
    """(label, material, params) of a road running along ``axis`` centred at ``center``."""
    marks = []
    if kind == "asphalt":
        if width > 5.5 and rng.random() < 0.5:
            yellow = (rng.uniform(200, 230), rng.uniform(160, 190), 40)
            marks += [dict(axis=axis, pos=center + s * 0.12, half_width=0.06, period=1, duty=1,
                           rgb=yellow) for s in (-1, 1)]
        else:
            marks.append(dict(axis=axis, pos=center, half_width=0.07, period=6.0, duty=0.5,
                              rgb=mats["white"]["rgb"]))
        return ASPHALT, m_asphalt, {**mats["asphalt"], "marks": marks}
    if kind == "cement":
        return CEMENT, m_cement, {**mats["cement"], "axis": axis, "center": center}
    if rng.random() < 0.6:
        for s in (-1, 1):
            marks.append(dict(axis=axis, pos=center + s * (width / 2 - 0.3), half_width=0.06,
                              period=3.0, duty=0.6, rgb=mats["white"]["rgb"]))
    return PEDROAD, m_asphalt, {**mats["pedroad"], "marks": marks}


def _camera(rng, yaw_range, x=0.0) -> dict[str, float]:
    return {"x": x, "h": rng.uniform(0.45, 0.9), "yaw": math.radians(rng.uniform(*yaw_range)),
            "pitch": math.radians(rng.uniform(3, 12)), "fov": math.radians(rng.uniform(65, 85))}


def _braille_gap(cam, depth: float, lateral: bool, rng) -> float:
    """Distance curb -> braille strip (m), kept within the context radius at that depth."""
    budget = 0.7 * CONTEXT_FRACTION * 2 * math.tan(cam["fov"] / 2)  # radius / focal length
    limit = budget * depth if lateral else budget * depth * depth / cam["h"]
    return float(rng.uniform(0.03, max(0.05, min(0.6, limit))))


def _buildings_along(scene, rng, x_face, side, z0, z1):
    """Facades along Z with their face at X = x_face on the given side (-1 left, +1 right)."""
    z = z0
    while z < z1:
        length = rng.uniform(6, 22)
        if rng.random() < 0.25:
            z += rng.uniform(1.5, 5)  # a gap between houses
            continue
        height = rng.uniform(3.5, 24)
        lo = (x_face - 12 if side < 0 else x_face, 0.0, z)
        hi = (x_face if side < 0 else x_face + 12, height, min(z + length, z1))
        scene.box(lo, hi, NONTRAV, m_facade, _facade_params(rng, 0, height))
        z += length


def _buildings_across(scene, rng, z_face, x0, x1):
    x = x0
    while x < x1:
        width = rng.uniform(6, 20)
        height = rng.uniform(3.5, 24)
        if rng.random() < 0.15:
            x += rng.uniform(2, 6)
            continue
        scene.box((x, 0.0, z_face), (min(x + width, x1), height, z_face + 12), NONTRAV, m_facade,
                  _facade_params(rng, 2, height))
        x += width


def _facade_params(rng, axis, height):
    rgb = np.array(_choice(rng, _FACADES)) * rng.uniform(0.85, 1.1)
    return {"rgb": tuple(rgb), "glass": (rng.uniform(40, 80), rng.uniform(55, 90),
                                         rng.uniform(70, 110)),
            "floor": rng.uniform(2.8, 3.4), "col": rng.uniform(1.4, 3.0), "axis": axis,
            "shop": rng.random() < 0.5, "height": height, "salt": int(rng.integers(1 << 20))}


def _car(scene, rng, center, along_axis):
    length, width, height = rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.7)
    half = (length / 2, width / 2) if along_axis == "x" else (width / 2, length / 2)
    lo = (center[0] - half[0], 0.0, center[1] - half[1])
    hi = (center[0] + half[0], height, center[1] + half[1])
    params = {"rgb": _choice(rng, _CARS), "glass": (35, 42, 50), "h": height,
              "salt": int(rng.integers(1 << 20))}
    scene.box(lo, hi, NONTRAV, m_car, params)


def _pole(scene, rng, x, z, height=None, width=0.14):
    height = rng.uniform(2.5, 5.5) if height is None else height
    grey = rng.uniform(70, 130)
    scene.box((x - width / 2, 0.0, z - width / 2), (x + width / 2, height, z + width / 2),
              NONTRAV, m_flat, {"rgb": (grey, grey, grey + 4), "salt": 3})


def _tree(scene, rng, x, z):
    trunk = rng.uniform(1.8, 2.6)
    scene.box((x - 0.13, 0.0, z - 0.13), (x + 0.13, trunk, z + 0.13), NONTRAV, m_flat,
              {"rgb": (90, 70, 52), "salt": 5})
    r = rng.uniform(0.9, 1.6)
    scene.box((x - r, trunk, z - r), (x + r, trunk + rng.uniform(1.5, 2.8), z + r), NONTRAV,
              m_foliage, {"rgb": (rng.uniform(50, 80), rng.uniform(95, 130), rng.uniform(35, 60)),
                          "salt": int(rng.integers(1 << 20))})


def _curb_along_z(scene, mats, x0, x1, z0, z1, road_side, height):
    """A curb strip X in [x0, x1]: ground strip, top face and the face towards the road."""
    params = {**mats["curb"], "axis": "z"}
    scene.regions.append(Region(x0, x1, z0, z1, CURB, m_curb, params))
    scene.box((x0, 0.0, z0), (x1, height, z1), CURB, m_curb, params,
              faces={(1, 1), (0, road_side)})


def _curb_along_x(scene, mats, z0, z1, x0, x1, road_side, height):
    params = {**mats["curb"], "axis": "x"}
    scene.regions.append(Region(x0, x1, z0, z1, CURB, m_curb, params))
    scene.box((x0, 0.0, z0), (x1, height, z1), CURB, m_curb, params,
              faces={(1, 1), (2, road_side)})


def _road_kind(rng) -> str:
    return _choice(rng, ("asphalt",) * 11 + ("cement",) * 4 + ("pedroad",) * 5)


def layout_street(rng: np.random.Generator) -> Scene:
    """Looking along a street: sidewalks, curbs and road converge to the vanishing point."""
    salt = int(rng.integers(1 << 20))
    mats = _materials(rng, salt)
    kind = _road_kind(rng)
    road_w = rng.uniform(5, 9) if kind == "asphalt" else rng.uniform(3.5, 6.5)
    curb_w, curb_h = rng.uniform(0.15, 0.3), rng.uniform(0.08, 0.15)
    walk = (rng.uniform(1.5, 3.5), rng.uniform(1.5, 3.5))
    verge = tuple(rng.uniform(0.6, 2.0) if rng.random() < 0.4 else 0.0 for _ in range(2))
    rl, rr = -road_w / 2, road_w / 2
    edges = {"left": (rl - curb_w - walk[0], rl - curb_w), "right": (rr + curb_w, rr + curb_w +
                                                                    walk[1])}
    x_build = (edges["left"][0] - verge[0], edges["right"][1] + verge[1])
    where = _choice(rng, ("left", "right", "left", "right", "road")) if kind == "asphalt" else \
        _choice(rng, ("left", "right", "road", "road"))
    if where == "road":
        cam_x = rng.uniform(rl + 0.8, rr - 0.8)
        yaw = (-8, 8)
    else:
        a, b = edges[where]
        near_curb = rng.uniform(0.3, min(1.5, b - a - 0.2))
        cam_x = b - near_curb if where == "left" else a + near_curb
        yaw = (0, 20) if where == "left" else (-20, 0)
    scene = Scene("street", _camera(rng, yaw, cam_x))
    z_end = rng.uniform(35, 75)

    R = scene.regions
    R.append(Region(-1e3, 1e3, -5, _FAR, NONTRAV, m_flat, mats["dirt"]))
    label, mat, params = _road(mats, rng, kind, "z", 0.0, road_w)
    R.append(Region(rl, rr, -5, z_end, label, mat, params))
    walk_params = {**mats["sidewalk"], "axis": "z"}
    for a, b in edges.values():
        R.append(Region(a, b, -5, z_end, SIDEWALK, m_blocks, walk_params))
    for x0, x1 in ((x_build[0], edges["left"][0]), (edges["right"][1], x_build[1])):
        if x1 - x0 > 0:
            R.append(Region(x0, x1, -5, z_end, GRASS, m_grass, mats["grass"]))

    # Crosswalk with curb ramps, or a lone curb ramp (a driveway) with braille paving.
    ramps: list[tuple[str, float, float]] = []
    crossing = rng.random() < (0.85 if kind == "asphalt" else 0.5)
    z0 = rng.uniform(3.5, 13)
    span = rng.uniform(3, 5.5)
    if crossing:
        R.append(Region(rl, rr, z0, z0 + span, CROSSWALK, m_crosswalk, {
            "alternate": "x", "origin": rl + rng.uniform(0, 0.5), "period": rng.uniform(0.9, 1.2),
            "duty": 0.5, "white": mats["white"]["rgb"], "road_fn": mat, "road": params,
            "salt": salt + 20}))
        if label == ASPHALT and rng.random() < 0.6:
            params["marks"] = list(params["marks"]) + [dict(
                axis="x", pos=z0 - rng.uniform(1.0, 2.5), half_width=0.15, period=1, duty=1,
                rgb=mats["white"]["rgb"])]
        sides = _choice(rng, (("left", "right"),) * 3 + (("left",), ("right",)))
        ramps = [(s, z0, z0 + span) for s in sides]
    elif rng.random() < 0.6:
        zr = rng.uniform(4, 12)
        ramps = [(_choice(rng, ("left", "right")), zr, zr + rng.uniform(2, 3.5))]

    braille = {**mats["braille"], "axis": "z"}
    for side, za, zb in ramps:
        gap = _braille_gap(scene.camera, za, lateral=True, rng=rng)
        depth = rng.uniform(0.3, 0.6)
        inset = rng.uniform(0.0, 0.4)
        if side == "left":
            xa, xb = edges["left"][1] - gap - depth, edges["left"][1] - gap
        else:
            xa, xb = edges["right"][0] + gap, edges["right"][0] + gap + depth
        R.append(Region(xa, xb, za + inset, zb - inset, BRAILLE, m_braille, braille))
        if rng.random() < 0.5:  # a guide line leading away from the ramp
            zc = (za + zb) / 2 + rng.uniform(-0.5, 0.5)
            xo = edges[side][0] if side == "left" else edges[side][1]
            lo, hi = (xo, xa) if side == "left" else (xb, xo)
            R.append(Region(lo, hi, zc - 0.15, zc + 0.15, BRAILLE, m_braille,
                            {**braille, "bars": True, "axis": "x"}))

    _curb_along_z(scene, mats, rl - curb_w, rl, -5, z_end, 1, curb_h)
    _curb_along_z(scene, mats, rr, rr + curb_w, -5, z_end, -1, curb_h)

    # Buildings, the far end of the street, and things standing about.
    _buildings_along(scene, rng, x_build[0], -1, rng.uniform(-3, 2), z_end)
    _buildings_along(scene, rng, x_build[1], 1, rng.uniform(-3, 2), z_end)
    _buildings_across(scene, rng, z_end, -z_end, z_end)
    busy = [(za - 1.0, zb + 1.0) for _, za, zb in ramps]
    for _ in range(int(rng.integers(0, 4))):
        side = _choice(rng, (-1, 1))
        zc = rng.uniform(4, z_end - 5)
        if any(a - 2.5 < zc < b + 2.5 for a, b in busy):
            continue
        x = (rl + 1.25) if side < 0 else (rr - 1.25)
        if where == "road" and abs(x - cam_x) < 1.5:
            continue
        _car(scene, rng, (x, zc), "z")
        busy.append((zc - 2.5, zc + 2.5))
    for _ in range(int(rng.integers(0, 4))):
        side = _choice(rng, ("left", "right"))
        zc = rng.uniform(3, z_end - 3)
        if any(a - 1 < zc < b + 1 for a, b in busy[:len(ramps)]):
            continue
        if rng.random() < 0.5:
            x = edges[side][1] - 0.4 if side == "left" else edges[side][0] + 0.4
            _pole(scene, rng, x, zc)
        else:
            x = edges[side][0] + 0.8 if side == "left" else edges[side][1] - 0.8
            _tree(scene, rng, x, zc)
    return scene


def layout_crossing(rng: np.random.Generator, indoor: bool = False) -> Scene:
    """Standing on a sidewalk facing a crossing: curbs run across the view (optionally from a
    lobby, ``indoor=True``, whose tiled floor fills the foreground)."""
    salt = int(rng.integers(1 << 20))
    mats = _materials(rng, salt)
    kind = _road_kind(rng)
    scene = Scene("doorway" if indoor else "crossing",
                  _camera(rng, (-10, 10) if indoor else (-25, 25)))
    cam = scene.camera
    door = rng.uniform(2.5, 4.0)
    zn = door + rng.uniform(1.5, 3.0) if indoor else rng.uniform(1.2, 3.5)
    curb_w, curb_h = rng.uniform(0.18, 0.32), rng.uniform(0.08, 0.15)
    road_w = rng.uniform(4.5, 9) if kind == "asphalt" else rng.uniform(3.5, 7)
    zr0, zr1 = zn + curb_w, zn + curb_w + road_w
    zf = zr1 + curb_w
    walk_far = rng.uniform(2, 4.5)
    verge = rng.uniform(0.6, 2.5) if rng.random() < 0.4 else 0.0
    z_build = zf + walk_far + verge

    R = scene.regions
    R.append(Region(-1e3, 1e3, -5, _FAR, NONTRAV, m_flat, mats["dirt"]))
    walk_params = {**mats["sidewalk"], "axis": "x"}
    R.append(Region(-80, 80, -5, zn, SIDEWALK, m_blocks, walk_params))
    label, mat, params = _road(mats, rng, kind, "x", (zr0 + zr1) / 2, road_w)
    R.append(Region(-80, 80, zr0, zr1, label, mat, params))
    R.append(Region(-80, 80, zf, zf + walk_far, SIDEWALK, m_blocks, walk_params))
    if verge:
        R.append(Region(-80, 80, zf + walk_far, z_build, GRASS, m_grass, mats["grass"]))
    if rng.random() < 0.35:  # a planted strip on the near side, away from the crossing
        s = _choice(rng, (-1, 1))
        x0 = s * rng.uniform(4.5, 7)
        R.append(Region(min(x0, s * 30), max(x0, s * 30), zn - rng.uniform(1.2, 2.5), zn - 0.5,
                        GRASS, m_grass, mats["grass"]))

    width = rng.uniform(3, 6)
    xc = rng.uniform(-3.5, 3.5) + zn * math.tan(cam["yaw"])
    xa, xb = xc - width / 2, xc + width / 2
    crossing = rng.random() < 0.88
    sides = ()
    if crossing:
        R.append(Region(xa, xb, zr0, zr1, CROSSWALK, m_crosswalk, {
            "alternate": "z", "origin": zr0 + rng.uniform(0.2, 0.6),
            "period": rng.uniform(0.9, 1.2), "duty": 0.5, "white": mats["white"]["rgb"],
            "road_fn": mat, "road": params, "salt": salt + 20}))
        if label == ASPHALT and rng.random() < 0.6:
            params["marks"] = list(params["marks"]) + [dict(
                axis="z", pos=xa - rng.uniform(1, 2.5), half_width=0.15, period=1, duty=1,
                rgb=mats["white"]["rgb"])]
        sides = _choice(rng, (("near", "far"),) * 3 + (("near",), ("far",)))
    braille = {**mats["braille"], "axis": "x"}
    for side in sides:
        inset = rng.uniform(0.0, 0.4)
        depth = rng.uniform(0.3, 0.6)
        if side == "near":
            gap = _braille_gap(cam, zn, lateral=False, rng=rng)
            za, zb = zn - gap - depth, zn - gap
            if indoor and za < 1.0:
                continue
            R.append(Region(xa + inset, xb - inset, za, zb, BRAILLE, m_braille, braille))
            if rng.random() < 0.6:  # guide line towards the robot
                x = xc + rng.uniform(-1, 1)
                R.append(Region(x - 0.15, x + 0.15, max(za - rng.uniform(1.5, 4), 0.3), za,
                                BRAILLE, m_braille, {**braille, "bars": True, "axis": "z"}))
        else:
            gap = rng.uniform(0.03, 0.5)
            R.append(Region(xa + inset, xb - inset, zf + gap, zf + gap + depth, BRAILLE,
                            m_braille, braille))

    _curb_along_x(scene, mats, zn, zr0, -80, 80, 1, curb_h)
    _curb_along_x(scene, mats, zr1, zf, -80, 80, -1, curb_h)
    _buildings_across(scene, rng, z_build, -2.5 * z_build, 2.5 * z_build)

    for _ in range(int(rng.integers(0, 3))):
        x = rng.uniform(-25, 25)
        if xa - 3 < x < xb + 3:
            continue
        lane = zr0 + road_w * _choice(rng, (0.25, 0.75))
        _car(scene, rng, (x, lane), "x")
    if crossing and rng.random() < 0.5:
        for x in (xa - 0.4, xb + 0.4):
            _pole(scene, rng, x, zn - 0.35, height=rng.uniform(0.7, 1.0), width=0.18)
    for _ in range(int(rng.integers(0, 3))):
        x = rng.uniform(-12, 12)
        if xa - 1 < x < xb + 1:
            continue
        if rng.random() < 0.5:
            _pole(scene, rng, x, zn - 0.4)
        else:
            _tree(scene, rng, x, zf + rng.uniform(0.8, walk_far - 0.5))

    if indoor:
        _lobby(scene, rng, mats, door=door)
    return scene


def _lobby(scene, rng, mats, door: float):
    """A lobby around the camera, open towards +Z at ``door``: tiled floor, walls, ceiling."""
    half = rng.uniform(1.3, 2.5)
    ceil = rng.uniform(2.4, 3.0)
    opening = rng.uniform(1.4, 2.0)
    wall = np.full(3, rng.uniform(170, 225)) + rng.uniform(-10, 10, 3)
    wall_p = {"rgb": tuple(wall), "noise": 8, "cell": 0.1, "salt": 11}
    scene.regions.append(Region(-half, half, -5, door, INDOOR, m_indoor, mats["indoor"]))
    cx = scene.camera["x"]
    for side in (-1, 1):  # side walls, seen from inside
        x = cx + side * half
        scene.quads.append(Quad(0, x, (0.0, -5.0), (ceil, door), NONTRAV, m_flat, wall_p,
                                (-float(side), 0.0, 0.0)))
    scene.quads.append(Quad(1, ceil, (cx - half, -5.0), (cx + half, door), NONTRAV, m_flat,
                            {**wall_p, "rgb": tuple(np.minimum(wall * 1.05, 255))},
                            (0.0, -1.0, 0.0)))
    scene.quads.append(Quad(2, door, (cx - half, opening), (cx + half, ceil), NONTRAV, m_flat,
                            wall_p, (0.0, 0.0, -1.0)))
    grey = rng.uniform(60, 120)
    for x in np.linspace(cx - half, cx + half, int(rng.integers(2, 5))):
        scene.box((x - 0.12, 0.0, door - 0.1), (x + 0.12, opening, door + 0.1), NONTRAV,
                  m_flat, {"rgb": (grey, grey, grey), "salt": 13})


# ---------------------------------------------------------------------------------------------
# Rendering


def _rays(cam: dict[str, float], h: int, w: int):
    f = w / (2 * math.tan(cam["fov"] / 2))
    a = ((np.arange(w, dtype=np.float32) + 0.5 - w / 2) / f)[None, :]
    b = (-(np.arange(h, dtype=np.float32) + 0.5 - h / 2) / f)[:, None]
    cp, sp = math.cos(cam["pitch"]), math.sin(cam["pitch"])
    cy, sy = math.cos(cam["yaw"]), math.sin(cam["yaw"])
    dy = b * cp - sp  # pitch down: forward tilts to -Y
    dz0 = b * sp + cp
    dx = a * cy + dz0 * sy
    dz = -a * sy + dz0 * cy
    shape = (h, w)
    return (np.broadcast_to(dx, shape).astype(np.float32),
            np.broadcast_to(dy, shape).astype(np.float32),
            np.broadcast_to(dz, shape).astype(np.float32), f)


def _windows(cam, f, h, w, quads: Sequence[Quad]) -> list[tuple[slice, slice] | None]:
    """Pixel windows holding each quad's projection (quads clipped to the near plane)."""
    if not quads:
        return []
    corners = np.zeros((len(quads), 4, 3))
    for n, q in enumerate(quads):
        a, b = [k for k in range(3) if k != q.axis]
        corners[n, :, q.axis] = q.pos
        corners[n, :, a] = (q.lo[0], q.hi[0], q.hi[0], q.lo[0])
        corners[n, :, b] = (q.lo[1], q.lo[1], q.hi[1], q.hi[1])
    px, py, pz = corners[..., 0] - cam["x"], corners[..., 1] - cam["h"], corners[..., 2]
    cy, sy = math.cos(cam["yaw"]), math.sin(cam["yaw"])
    cp, sp = math.cos(cam["pitch"]), math.sin(cam["pitch"])
    dz0 = px * sy + pz * cy
    cam_pts = np.stack([px * cy - pz * sy, py * cp + dz0 * sp, -py * sp + dz0 * cp], -1)
    near = 0.05
    front = (cam_pts[..., 2] >= near).all(1)
    depth = np.where(front[:, None], cam_pts[..., 2], 1.0)
    xs = w / 2 + f * cam_pts[..., 0] / depth
    ys = h / 2 - f * cam_pts[..., 1] / depth
    boxes = np.stack([xs.min(1), xs.max(1), ys.min(1), ys.max(1)], 1)
    for n in np.flatnonzero(~front):
        kept = _clip_near(cam_pts[n], near)
        if len(kept):
            kx = w / 2 + f * kept[:, 0] / kept[:, 2]
            ky = h / 2 - f * kept[:, 1] / kept[:, 2]
            boxes[n] = kx.min(), kx.max(), ky.min(), ky.max()
        else:
            boxes[n] = -1, -1, -1, -1
    lo = np.maximum(np.floor(boxes[:, [0, 2]]), 0).astype(int)
    hi = np.minimum(np.ceil(boxes[:, [1, 3]]) + 1, (w, h)).astype(int)
    return [(slice(y0, y1), slice(x0, x1)) if x0 < x1 and y0 < y1 else None
            for (x0, y0), (x1, y1) in zip(lo.tolist(), hi.tolist(), strict=True)]


def _clip_near(pts: np.ndarray, near: float) -> np.ndarray:
    """The part of a camera-space polygon in front of the near plane (Sutherland-Hodgman)."""
    kept = []
    for k in range(len(pts)):
        p, r = pts[k], pts[(k + 1) % len(pts)]
        if p[2] >= near:
            kept.append(p)
        if (p[2] >= near) != (r[2] >= near):
            kept.append(p + (near - p[2]) / (r[2] - p[2]) * (r - p))
    return np.array(kept).reshape(-1, 3)


def render(scene: Scene, size: tuple[int, int], rng: np.random.Generator,
           apply_context_rule: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast ``scene`` at ``size`` = (h, w): uint8 RGB image and uint8 SFS labels."""
    h, w = int(size[0]), int(size[1])
    cam = scene.camera
    dx, dy, dz, f = _rays(cam, h, w)
    ox, oy = cam["x"], cam["h"]

    # Ground plane: painter's order over the regions, each tested only inside its window.
    down = dy < -1e-6
    tg = np.where(down, oy / np.where(down, -dy, 1.0), 0.0).astype(np.float32)
    gx, gz = ox + tg * dx, tg * dz
    ground = down & (gz < _FAR)
    t = np.where(ground, tg, np.inf).astype(np.float32)
    surface = np.full((h, w), -1, np.int32)
    flat_regions = [Quad(1, 0.0, (r.x0, r.z0), (r.x1, r.z1), r.label, r.material, r.params,
                         (0.0, 1.0, 0.0)) for r in scene.regions]
    windows = _windows(cam, f, h, w, flat_regions + scene.quads)
    for i, r in enumerate(scene.regions):
        window = windows[i]
        if window is None:
            continue
        x, z = gx[window], gz[window]
        inside = ground[window] & (x >= r.x0) & (x < r.x1) & (z >= r.z0) & (z < r.z1)
        surface[window][inside] = i

    # Vertical and raised faces: nearest hit wins.
    n_regions = len(scene.regions)
    origin = (ox, oy, 0.0)
    rays = (dx, dy, dz)
    for qi, q in enumerate(scene.quads):
        window = windows[n_regions + qi]
        if window is None:
            continue
        a, b = [k for k in range(3) if k != q.axis]
        with np.errstate(divide="ignore", invalid="ignore"):
            tq = (q.pos - origin[q.axis]) / rays[q.axis][window]
        u = origin[a] + tq * rays[a][window]
        v = origin[b] + tq * rays[b][window]
        tw = t[window]
        hit = ((tq > 1e-4) & (tq < tw) & (u >= q.lo[0]) & (u <= q.hi[0])
               & (v >= q.lo[1]) & (v <= q.hi[1]))
        tw[hit] = tq[hit]
        surface[window][hit] = n_regions + qi
    finite = np.isfinite(t)
    tt = np.where(finite, t, 0.0)
    HX, HY, HZ = ox + tt * dx, oy + tt * dy, tt * dz

    # Texturing, one surface at a time (pixels grouped by one sort).
    image = np.zeros((h * w, 3), np.float32)
    label = np.zeros(h * w, np.uint8)
    flat = surface.ravel()
    order = np.argsort(flat, kind="stable")
    sids, starts = np.unique(flat[order], return_index=True)
    bounds = list(starts) + [flat.size]
    HX, HY, HZ = HX.ravel(), HY.ravel(), HZ.ravel()
    light = scene.light
    for k, sid in enumerate(sids):
        idx = order[bounds[k]:bounds[k + 1]]
        if sid < 0:
            ray = np.stack([dx.ravel()[idx], dy.ravel()[idx], dz.ravel()[idx]], 1)
            elev = ray[:, 1] / np.linalg.norm(ray, axis=1)
            mix = np.clip(elev, 0, 1)[:, None] ** 0.6
            image[idx] = (np.asarray(scene.sky["horizon"], np.float32)[None] * (1 - mix)
                          + np.asarray(scene.sky["zenith"], np.float32)[None] * mix)
            label[idx] = NONTRAV
            continue
        if sid < n_regions:
            item, shade = scene.regions[sid], 1.0
        else:
            item = scene.quads[sid - n_regions]
            # Curbs take the ground's light on every face: one colour distribution for both.
            shade = 1.0 if item.label == CURB else _shade(light, item.normal)
        image[idx] = item.material(HX[idx], HY[idx], HZ[idx], item.params) * shade
        label[idx] = item.label
    image, label = image.reshape(h, w, 3), label.reshape(h, w)

    if apply_context_rule:
        label = curb_context_rule(label, context_radius(w))
    image = image * np.asarray(light["cast"], np.float32) * light["gain"]
    image += rng.standard_normal(image.shape, dtype=np.float32) * np.float32(light["noise"])
    return np.clip(image + 0.5, 0, 255).astype(np.uint8), label


def curb_context_rule(label: np.ndarray, radius: float) -> np.ndarray:
    """Curb pixels within ``radius`` px of a braille-block pixel become traversable curbs."""
    curb = (label == TRAV_CURB) | (label == NONTRAV_CURB)
    out = label.copy()
    out[curb] = NONTRAV_CURB
    braille = label == BRAILLE
    if curb.any() and braille.any():
        dist = cv2.distanceTransform((~braille).astype(np.uint8), cv2.DIST_L2,
                                     cv2.DIST_MASK_PRECISE)
        out[curb & (dist <= radius)] = TRAV_CURB
    return out


def _shade(light, normal) -> float:
    n = np.asarray(normal, np.float32)
    lit = light["ambient"] + (1 - light["ambient"]) * max(0.0, float(n @ light["sun"]))
    return float(min(lit / light["ground"], 1.15))


def _environment(rng: np.random.Generator, scene: Scene) -> None:
    overcast = rng.random() < 0.4
    if overcast:
        g = rng.uniform(170, 215)
        scene.sky = {"horizon": (g + 10, g + 10, g + 12), "zenith": (g - 20, g - 15, g - 8)}
    else:
        scene.sky = {"horizon": (rng.uniform(185, 215), rng.uniform(200, 225), 235),
                     "zenith": (rng.uniform(60, 110), rng.uniform(120, 160), rng.uniform(200, 240))}
    elev, az = rng.uniform(0.35, 1.2), rng.uniform(0, 2 * math.pi)
    sun = np.array([math.cos(elev) * math.sin(az), math.sin(elev), math.cos(elev) * math.cos(az)],
                   np.float32)
    ambient = rng.uniform(0.7, 0.85) if overcast else rng.uniform(0.45, 0.7)
    scene.light = {"sun": sun, "ambient": ambient,
                   "ground": ambient + (1 - ambient) * float(sun[1]),
                   "cast": tuple(1 + rng.normal(0, 0.035, 3)), "gain": rng.uniform(0.78, 1.12),
                   "noise": rng.uniform(1.5, 5.0)}


def make_scene(rng: np.random.Generator, layout: str | None = None) -> Scene:
    """Sample a scene description (size independent)."""
    layout = layout or LAYOUTS[int(rng.choice(len(LAYOUTS), p=LAYOUT_P))]
    if layout == "street":
        scene = layout_street(rng)
    elif layout in ("crossing", "doorway"):
        scene = layout_crossing(rng, indoor=layout == "doorway")
    else:
        raise ValueError(f"unknown synthetic layout '{layout}' (one of {LAYOUTS})")
    _environment(rng, scene)
    return scene


def render_scene(seed: int, index: int, size: tuple[int, int] = (96, 128), split: str = "train",
                 layout: str | None = None) -> dict[str, Any]:
    """Scene ``index`` of ``split`` for ``seed``: ``{'image', 'label', 'name', 'layout'}``.

    The same arguments always give the same scene; the split offsets the seed so train, val and
    test never share scenes. A sampled scene with fewer than 0.2 % curb pixels in view is redrawn
    (deterministically), so every scene contains curbs.
    """
    if split not in SPLIT_OFFSETS:
        raise ValueError(f"unknown split '{split}' for synthetic scenes ({list(SPLIT_OFFSETS)})")
    h, w = int(size[0]), int(size[1])
    if h < 8 or w < 8:
        raise ValueError(f"synthetic scene size {size} is too small (at least 8x8)")
    for attempt in range(16):
        rng = np.random.default_rng([int(seed), SPLIT_OFFSETS[split], int(index), attempt])
        scene = make_scene(rng, layout)
        image, label = render(scene, (h, w), rng)
        curbs = np.count_nonzero(label >= TRAV_CURB)
        if curbs >= 0.002 * h * w:
            break
    return {"image": image, "label": label, "name": f"synthetic_{split}_{index:05d}",
            "layout": scene.layout}


class SyntheticSource:
    """``count`` synthetic scenes of one split, rendered on demand and kept in a small cache."""

    def __init__(self, count: int, size: tuple[int, int] = (96, 128), seed: int = 0,
                 split: str = "train", table: ClassTable = SFS_CLASSES,
                 cache_bytes: int = 256 << 20):
        if count <= 0:
            raise ValueError(f"data.synthetic_count must be positive, got {count}")
        if table.names != SFS_CLASSES.names:
            raise ValueError(f"data.classes: synthetic scenes are labelled with the "
                             f"{len(SFS_CLASSES)} SFS classes {SFS_CLASSES.names}; the class "
                             f"table '{table.name}' has {table.names}")
        if split not in SPLIT_OFFSETS:
            raise ValueError(f"unknown split '{split}' for synthetic scenes "
                             f"({list(SPLIT_OFFSETS)})")
        self.count, self.size, self.seed, self.split = int(count), tuple(size), int(seed), split
        self.table = table
        self.image_size = (int(size[0]), int(size[1]))  # every item has this size
        per_item = int(size[0]) * int(size[1]) * 4
        self._cache_items = max(0, cache_bytes // max(per_item, 1))
        self._cache: dict[int, dict[str, Any]] = {}

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, i: int) -> dict[str, Any]:
        i = int(i)
        if not 0 <= i < self.count:
            raise IndexError(f"synthetic scene {i} out of range 0..{self.count - 1}")
        item = self._cache.get(i)
        if item is None:
            scene = render_scene(self.seed, i, self.size, self.split)
            item = {"image": scene["image"], "label": scene["label"], "name": scene["name"]}
            if len(self._cache) < self._cache_items:
                self._cache[i] = item
        return dict(item)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_cache"] = {}  # workers render their own
        return state

    def __repr__(self) -> str:
        return (f"SyntheticSource(split={self.split!r}, count={self.count}, size={self.size}, "
                f"seed={self.seed})")
