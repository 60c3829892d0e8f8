"""Line-of-sight perception and observation building, vectorised in numpy.

Occluders are rectangles; a sight line crosses a convex rectangle iff it crosses one of its two diagonals
(or ends inside it), so two segment tests per occluder suffice.
"""

from __future__ import annotations

import numpy as np

N_OBJ = 8
GRID = 32
CELL = 2.0


def rect_corners(xy: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Corners (n, 4, 2) of oriented rectangles, in order front-left, front-right, rear-right, rear-left."""
    c, s = np.cos(heading), np.sin(heading)
    fwd = np.stack([c, s], -1) * (length / 2)[..., None]
    left = np.stack([-s, c], -1) * (width / 2)[..., None]
    return np.stack([xy + fwd + left, xy + fwd - left, xy - fwd - left, xy - fwd + left], -2)


def axis_rect_corners(rects: np.ndarray) -> np.ndarray:
    """Corners (m, 4, 2) of axis-aligned rectangles given as rows (x0, y0, x1, y1)."""
    r = np.asarray(rects, dtype=float).reshape(-1, 4)
    return np.stack(
        [r[:, [0, 1]], r[:, [2, 1]], r[:, [2, 3]], r[:, [0, 3]]], axis=1
    )


def diagonals(corners: np.ndarray) -> np.ndarray:
    """The two diagonals (2m, 2, 2) of each rectangle in corners (m, 4, 2)."""
    d1 = corners[:, [0, 2]]
    d2 = corners[:, [1, 3]]
    return np.concatenate([d1, d2], axis=0)


def blocked(origin: np.ndarray, targets: np.ndarray, segs: np.ndarray, seg_owner: np.ndarray | None = None,
            target_owner: np.ndarray | None = None) -> np.ndarray:
    """For each target point (k, 2): does the sight line from origin cross any segment (m, 2, 2)?

    A segment whose owner equals the target's owner is ignored (a vehicle does not hide itself).
    """
    k = targets.shape[0]
    if segs.shape[0] == 0 or k == 0:
        return np.zeros(k, dtype=bool)
    d1 = targets - origin  # (k, 2)
    a = segs[:, 0]  # (m, 2)
    d2 = segs[:, 1] - a  # (m, 2)
    denom = d1[:, None, 0] * d2[None, :, 1] - d1[:, None, 1] * d2[None, :, 0]  # (k, m)
    ao = a - origin  # (m, 2)
    tnum = ao[None, :, 0] * d2[None, :, 1] - ao[None, :, 1] * d2[None, :, 0]  # (1, m)
    unum = ao[None, :, 0] * d1[:, None, 1] - ao[None, :, 1] * d1[:, None, 0]  # (k, m)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = tnum / denom
        u = unum / denom
    hit = (np.abs(denom) > 1e-12) & (t > 0) & (t < 1) & (u >= 0) & (u <= 1)
    if seg_owner is not None and target_owner is not None:
        hit &= seg_owner[None, :] != target_owner[:, None]
    return hit.any(axis=1)


def vehicle_visibility(origin: np.ndarray, corners: np.ndarray, centres: np.ndarray, owners: np.ndarray,
                       segs: np.ndarray, seg_owner: np.ndarray, sensor_range: float) -> np.ndarray:
    """(n,) bool: a vehicle is visible if its centre or any corner is in range and not occluded."""
    n = centres.shape[0]
    if n == 0:
        return np.zeros(0, dtype=bool)
    pts = np.concatenate([centres[:, None], corners], axis=1).reshape(-1, 2)  # (5n, 2)
    own = np.repeat(owners, 5)
    in_range = np.linalg.norm(pts - origin, axis=1) <= sensor_range
    ok = in_range & ~blocked(origin, pts, segs, seg_owner, own)
    return ok.reshape(n, 5).any(axis=1)


def _grid_offsets() -> np.ndarray:
    r = np.arange(GRID)
    fwd = (GRID / 2 - 0.5 - r) * CELL  # row index decreasing = forward
    left = (GRID / 2 - 0.5 - r) * CELL  # column index increasing = to the right
    f, lft = np.meshgrid(fwd, left, indexing="ij")
    return np.stack([f, lft], -1).reshape(-1, 2)


_OFFS = _grid_offsets()  # (1024, 2) cell centres in the ego frame (forward, left)


def grid_world_points(ego_xy: np.ndarray, ego_h: float) -> np.ndarray:
    """World coordinates (1024, 2) of the grid cell centres for an ego pose."""
    c, s = np.cos(ego_h), np.sin(ego_h)
    x = ego_xy[0] + c * _OFFS[:, 0] - s * _OFFS[:, 1]
    y = ego_xy[1] + s * _OFFS[:, 0] + c * _OFFS[:, 1]
    return np.stack([x, y], 1)


def world_to_cell(ego_xy: np.ndarray, ego_h: float, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grid (row, col) indices of world points; out-of-grid points get -1."""
    d = pts - ego_xy
    c, s = np.cos(ego_h), np.sin(ego_h)
    f = c * d[:, 0] + s * d[:, 1]
    lft = -s * d[:, 0] + c * d[:, 1]
    row = np.floor(GRID / 2 - f / CELL).astype(int)
    col = np.floor(GRID / 2 - lft / CELL).astype(int)
    bad = (row < 0) | (row >= GRID) | (col < 0) | (col >= GRID)
    row[bad] = -1
    col[bad] = -1
    return row, col


def build_grid(ego_xy: np.ndarray, ego_h: float, sensor: np.ndarray, xy: np.ndarray, heading: np.ndarray,
               length: np.ndarray, width: np.ndarray, segs: np.ndarray, sensor_range: float) -> np.ndarray:
    """(2, 32, 32) float32: occupancy of the given (visible) vehicles and the visibility channel."""
    cells = grid_world_points(ego_xy, ego_h)
    vis = (np.linalg.norm(cells - sensor, axis=1) <= sensor_range) & ~blocked(sensor, cells, segs)
    occ = np.zeros(cells.shape[0], dtype=bool)
    if xy.shape[0]:
        d = cells[None] - xy[:, None]  # (n, 1024, 2)
        c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
        lon = d[..., 0] * c + d[..., 1] * s
        lat = -d[..., 0] * s + d[..., 1] * c
        # Inflate by ~half a cell so a 2 m wide car always marks at least one cell.
        inside = (np.abs(lon) <= length[:, None] / 2 + 0.7) & (np.abs(lat) <= width[:, None] / 2 + 0.7)
        occ = inside.any(axis=0) & vis
    out = np.empty((2, GRID * GRID), dtype=np.float32)
    out[0] = occ
    out[1] = vis
    return out.reshape(2, GRID, GRID)


def build_objects(ego_xy: np.ndarray, ego_h: float, xy: np.ndarray, heading: np.ndarray, length: np.ndarray,
                  width: np.ndarray, speed: np.ndarray | None = None) -> np.ndarray:
    """(N_OBJ, 7) float32 rows [present, x, y, cos h, sin h, length, width] in the ego frame, nearest first;
    with `speed` (m/s along each heading), (N_OBJ, 9) rows that add the velocity [vx, vy] in the ego frame."""
    out = np.zeros((N_OBJ, 7 if speed is None else 9), dtype=np.float32)
    n = xy.shape[0]
    if n == 0:
        return out
    d = xy - ego_xy
    c, s = np.cos(ego_h), np.sin(ego_h)
    fx = c * d[:, 0] + s * d[:, 1]
    fy = -s * d[:, 0] + c * d[:, 1]
    order = np.argsort(fx * fx + fy * fy, kind="stable")[:N_OBJ]
    rel = heading[order] - ego_h
    k = len(order)
    out[:k, 0] = 1.0
    out[:k, 1] = fx[order]
    out[:k, 2] = fy[order]
    out[:k, 3] = np.cos(rel)
    out[:k, 4] = np.sin(rel)
    out[:k, 5] = length[order]
    out[:k, 6] = width[order]
    if speed is not None:
        out[:k, 7] = speed[order] * out[:k, 3]
        out[:k, 8] = speed[order] * out[:k, 4]
    return out
