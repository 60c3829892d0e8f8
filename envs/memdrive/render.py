"""Top-view rendering in pure numpy (works headless, no pygame display needed)."""

from __future__ import annotations

from typing import Any

import numpy as np

import memdrive.perception as P
from memdrive.vehicles import BOX, LANE_WIDTH

HALF_EXTENT = 45.0  # metres shown either side of the intersection centre
GRASS = np.array([70, 105, 70], np.uint8)
ROAD = np.array([95, 95, 100], np.uint8)
LINE = np.array([235, 235, 235], np.uint8)
OCCLUDER = np.array([120, 80, 50], np.uint8)
EGO = np.array([40, 200, 60], np.uint8)
VISIBLE = np.array([60, 120, 230], np.uint8)
HIDDEN = np.array([230, 60, 200], np.uint8)


def _pixel_centres(size: int) -> tuple[np.ndarray, np.ndarray]:
    m = (np.arange(size) + 0.5) / size * 2 * HALF_EXTENT - HALF_EXTENT
    x, y = np.meshgrid(m, m[::-1])  # row 0 is the top (largest y)
    return x, y


def _fill_rect(img: np.ndarray, x: np.ndarray, y: np.ndarray, cx: float, cy: float, h: float, length: float,
               width: float, colour: np.ndarray, outline: bool = False) -> None:
    c, s = np.cos(h), np.sin(h)
    dx, dy = x - cx, y - cy
    lon = dx * c + dy * s
    lat = -dx * s + dy * c
    inside = (np.abs(lon) <= length / 2) & (np.abs(lat) <= width / 2)
    if outline:
        # Hidden vehicles: outline plus a cross, so they read as "there but not seen".
        px = 2 * HALF_EXTENT / img.shape[0]
        core = (np.abs(lon) <= length / 2 - 1.5 * px) & (np.abs(lat) <= width / 2 - 1.5 * px)
        diag = np.abs(np.abs(lon) * width - np.abs(lat) * length) < px * length
        inside = inside & (~core | diag)
    img[inside] = colour


def draw(env: Any) -> np.ndarray:
    """Render the current state of a memdrive env (a `MemDriveEnv`: typed loosely, the scenario module imports
    this one) to an (H, W, 3) uint8 array."""
    size = int(env.config["render_size"])
    x, y = _pixel_centres(size)
    img = np.empty((size, size, 3), np.uint8)
    img[:] = GRASS
    road = (np.abs(x) <= LANE_WIDTH) | (np.abs(y) <= LANE_WIDTH)
    img[road] = ROAD
    # Centre lines (dashed) and stop lines on the approaches.
    dash = (np.floor((x + y) / 2.0) % 2) == 0
    centre = ((np.abs(x) < 0.12) & (np.abs(y) > BOX)) | ((np.abs(y) < 0.12) & (np.abs(x) > BOX))
    img[centre & dash] = LINE
    for a in env.STOP_APPROACHES:
        c, s = round(np.cos(a * np.pi / 2)), round(np.sin(a * np.pi / 2))
        # Stop line of approach a: the segment x in [0, 4] at y = -BOX, rotated by a quarter turns.
        xr = c * x + s * y
        yr = -s * x + c * y
        img[(xr >= 0) & (xr <= LANE_WIDTH) & (np.abs(yr + BOX) < 0.3)] = LINE
    # Shade what the ego cannot see (coarse visibility field, upsampled).
    coarse = 96
    cx, cy = _pixel_centres(coarse)
    pts = np.stack([cx.ravel(), cy.ravel()], 1)
    segs, _ = env._occluder_segments()
    sensor = env.sensor_point()
    vis = (np.linalg.norm(pts - sensor, axis=1) <= env.config["sensor_range"]) & ~P.blocked(sensor, pts, segs)
    vis = vis.reshape(coarse, coarse)
    rep = -(-size // coarse)
    vis_full = np.repeat(np.repeat(vis, rep, 0), rep, 1)[:size, :size]
    img[~vis_full] = (img[~vis_full] * 0.45).astype(np.uint8)
    for x0, y0, x1, y1 in env.occluder_rects:
        img[(x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)] = OCCLUDER
    visible = env.visible_mask()
    for k, v in enumerate(env.vehicles):
        if not v.active:
            continue
        px, py = env.xy[k]
        h = float(env.heading[k])
        if k == 0:
            _fill_rect(img, x, y, px, py, h, v.length, v.width, EGO)
        elif v.occludes:
            _fill_rect(img, x, y, px, py, h, v.length, v.width, OCCLUDER if not visible[k] else VISIBLE * 0.6)
        elif visible[k]:
            _fill_rect(img, x, y, px, py, h, v.length, v.width, VISIBLE)
        else:
            _fill_rect(img, x, y, px, py, h, v.length, v.width, HIDDEN, outline=True)
    return img
