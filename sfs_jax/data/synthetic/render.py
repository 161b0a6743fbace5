"""Ray-casting a scene from the pinhole camera, and the braille-context rule that labels curbs."""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from sfs_jax.data.synthetic.scene import (
    BRAILLE,
    CURB,
    NONTRAV,
    NONTRAV_CURB,
    TRAV_CURB,
    Quad,
    Scene,
)

CONTEXT_FRACTION = 0.06  # context radius as a fraction of the image width


_FAR = 120.0  # metres; ground beyond is not drawn (the horizon haze is sky)


def context_radius(width: int) -> float:
    """Pixels: a curb pixel this close to a braille-block pixel is a traversable curb."""
    return max(2.0, CONTEXT_FRACTION * width)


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
