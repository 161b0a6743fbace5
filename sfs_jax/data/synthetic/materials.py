"""Floor and object textures as functions of world coordinates (hash noise, so resolution
independent and deterministic), and each scene's sampled texture parameters."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from sfs_jax.data.synthetic.scene import _choice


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
