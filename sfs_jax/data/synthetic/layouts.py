"""Scene layouts: 'street' (along a street with crosswalk and curb ramps), 'crossing' (a
sidewalk facing a crossing) and 'doorway' (leaving a lobby towards a crossing), plus light
and sky."""

from __future__ import annotations

import math

import numpy as np

from sfs_jax.data.synthetic.materials import (
    _CARS,
    _FACADES,
    _materials,
    m_asphalt,
    m_blocks,
    m_braille,
    m_car,
    m_cement,
    m_crosswalk,
    m_curb,
    m_facade,
    m_flat,
    m_foliage,
    m_grass,
    m_indoor,
)
from sfs_jax.data.synthetic.render import _FAR, CONTEXT_FRACTION
from sfs_jax.data.synthetic.scene import (
    ASPHALT,
    BRAILLE,
    CEMENT,
    CROSSWALK,
    CURB,
    GRASS,
    INDOOR,
    NONTRAV,
    PEDROAD,
    SIDEWALK,
    Quad,
    Region,
    Scene,
    _choice,
)

LAYOUTS = ("street", "crossing", "doorway")


LAYOUT_P = (0.5, 0.35, 0.15)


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


def _street_viewpoint(rng, kind, edges, rl, rr):
    """Where the robot stands (a sidewalk or the road), its x and its yaw range."""
    where = _choice(rng, ("left", "right", "left", "right", "road")) if kind == "asphalt" else \
        _choice(rng, ("left", "right", "road", "road"))
    if where == "road":
        return where, rng.uniform(rl + 0.8, rr - 0.8), (-8, 8)
    a, b = edges[where]
    near_curb = rng.uniform(0.3, min(1.5, b - a - 0.2))
    cam_x = b - near_curb if where == "left" else a + near_curb
    return where, cam_x, ((0, 20) if where == "left" else (-20, 0))


def _street_crossing(R, rng, mats, kind, salt, road, surface):
    """A crosswalk with curb ramps, or a lone curb ramp (a driveway): the ramps (side, z0, z1)."""
    (rl, rr), (label, mat, params) = road, surface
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
        return [(s, z0, z0 + span) for s in sides]
    if rng.random() < 0.6:
        zr = rng.uniform(4, 12)
        return [(_choice(rng, ("left", "right")), zr, zr + rng.uniform(2, 3.5))]
    return []


def _street_braille(scene, rng, mats, ramps, edges):
    """Tactile paving on the sidewalk beside every ramp, sometimes with a guide line."""
    braille = {**mats["braille"], "axis": "z"}
    for side, za, zb in ramps:
        gap = _braille_gap(scene.camera, za, lateral=True, rng=rng)
        depth = rng.uniform(0.3, 0.6)
        inset = rng.uniform(0.0, 0.4)
        if side == "left":
            xa, xb = edges["left"][1] - gap - depth, edges["left"][1] - gap
        else:
            xa, xb = edges["right"][0] + gap, edges["right"][0] + gap + depth
        scene.regions.append(Region(xa, xb, za + inset, zb - inset, BRAILLE, m_braille, braille))
        if rng.random() < 0.5:  # a guide line leading away from the ramp
            zc = (za + zb) / 2 + rng.uniform(-0.5, 0.5)
            xo = edges[side][0] if side == "left" else edges[side][1]
            lo, hi = (xo, xa) if side == "left" else (xb, xo)
            scene.regions.append(Region(lo, hi, zc - 0.15, zc + 0.15, BRAILLE, m_braille,
                                        {**braille, "bars": True, "axis": "x"}))


def _street_clutter(scene, rng, ramps, edges, road, viewpoint, z_end):
    """Parked cars off the ramps (and off the camera on the road), poles and trees."""
    (rl, rr), (where, cam_x) = road, viewpoint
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
    where, cam_x, yaw = _street_viewpoint(rng, kind, edges, rl, rr)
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

    ramps = _street_crossing(R, rng, mats, kind, salt, (rl, rr), (label, mat, params))
    _street_braille(scene, rng, mats, ramps, edges)

    _curb_along_z(scene, mats, rl - curb_w, rl, -5, z_end, 1, curb_h)
    _curb_along_z(scene, mats, rr, rr + curb_w, -5, z_end, -1, curb_h)

    # Buildings, the far end of the street, and things standing about.
    _buildings_along(scene, rng, x_build[0], -1, rng.uniform(-3, 2), z_end)
    _buildings_along(scene, rng, x_build[1], 1, rng.uniform(-3, 2), z_end)
    _buildings_across(scene, rng, z_end, -z_end, z_end)
    _street_clutter(scene, rng, ramps, edges, (rl, rr), (where, cam_x), z_end)
    return scene


def _crossing_walk(scene, rng, mats, salt, rows, indoor, surface):
    """The crosswalk across the road and braille paving on its near and/or far side; returns
    whether there is a crossing and its extent ``(xa, xb, centre)``."""
    (zn, zr0, zr1, zf), (label, mat, params) = rows, surface
    R, cam = scene.regions, scene.camera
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
    return crossing, (xa, xb, xc)


def _crossing_clutter(scene, rng, crossing, extent, rows, road_w, walk_far):
    """Cars on the road beside the crosswalk, bollards at it, poles and trees."""
    (xa, xb), (zn, zr0, zf) = extent, rows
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


def layout_crossing(rng: np.random.Generator, indoor: bool = False) -> Scene:
    """Standing on a sidewalk facing a crossing: curbs run across the view (optionally from a
    lobby, ``indoor=True``, whose tiled floor fills the foreground)."""
    salt = int(rng.integers(1 << 20))
    mats = _materials(rng, salt)
    kind = _road_kind(rng)
    scene = Scene("doorway" if indoor else "crossing",
                  _camera(rng, (-10, 10) if indoor else (-25, 25)))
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

    crossing, (xa, xb, xc) = _crossing_walk(scene, rng, mats, salt, (zn, zr0, zr1, zf), indoor,
                                            (label, mat, params))

    _curb_along_x(scene, mats, zn, zr0, -80, 80, 1, curb_h)
    _curb_along_x(scene, mats, zr1, zf, -80, 80, -1, curb_h)
    _buildings_across(scene, rng, z_build, -2.5 * z_build, 2.5 * z_build)

    _crossing_clutter(scene, rng, crossing, (xa, xb), (zn, zr0, zf), road_w, walk_far)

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
