"""Coverage is part of safety: creep where no live edge node sees the bed's path.

Pure core: numpy in, numpy/dataclass out, no I/O, no clock.

Coverage map. The free space (the hallway's rectangles) is cut into square
cells of side h (`[central.coverage] cell_m`). Camera c of node n sees cell g
when every point at the configured heights z_k above the cell centre projects
into its image (at least `image_margin_px` inside the border):

    seen[n, g] = OR_c AND_k in_image_c(project_c([x_g, y_g, z_k]))

and the walls do not hide it: the floor segment from the camera's foot point to
the cell centre stays in free space (sampled every h/2; walls are floor to
ceiling). A point q is covered by the live nodes L when its cell is seen by one of them;
points outside the free space (walls) hold nobody and count as covered.

Path check. With the bed's speed v (the larger of the planned and the applied
wheel speed), the distance it needs to slow to creep speed v_c is

    s_b = v T_r + max(v^2 - v_c^2, 0) / (2 a)

The planned states (the current pose, then the plan's predicted states) are
taken up to arclength s_b + h (interpolated, extended straight along the last
direction when the plan is shorter, resampled every h); the border of the
footprint inflated by `margin_m` is sampled at each of them. If any sample is
in free space no live node covers, the path is uncovered and the command's
wheel speeds are capped:

    v_cap = max(v_c, |v|_prev - r dt)      (the cap falls at the wheel rate limit r)
    [v_f, v_r] <- s [v_f, v_r],  s = min(1, v_cap / max(|v_f|, |v_r|))   (steering kept)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge_node.camera import CameraGeometry
from schemas.geometry import footprint_border_points, hallway_rects, to_world

_MIN_STEP_M = 1e-6


@dataclass(frozen=True)
class CoverageMap:
    """Which node sees which floor cell.

    origin (2,) lower-left corner of the grid, cell (m), shape (ny, nx),
    free (ny, nx) bool: the cell centre is in free space,
    seen (N, ny, nx) bool per node (order of ``node_ids``).
    """

    node_ids: tuple[str, ...]
    origin: np.ndarray
    cell: float
    free: np.ndarray
    seen: np.ndarray

    @classmethod
    def from_site(cls, site) -> "CoverageMap":
        """From a SiteConfig: its nodes' cameras, its hallway, `[central.coverage]`."""
        return cls.build(site.nodes, site.hallway, site.central.coverage)

    @classmethod
    def build(cls, nodes, hallway, cfg) -> "CoverageMap":
        rects = hallway_rects(hallway)  # (S, 4)
        h = float(cfg.cell_m)
        x0, y0 = rects[:, 0].min(), rects[:, 2].min()
        nx = int(np.ceil((rects[:, 1].max() - x0) / h))
        ny = int(np.ceil((rects[:, 3].max() - y0) / h))
        xc = x0 + (np.arange(nx) + 0.5) * h
        yc = y0 + (np.arange(ny) + 0.5) * h
        gx, gy = np.meshgrid(xc, yc)  # (ny, nx)
        free = _in_free(gx, gy, rects)
        heights = np.asarray(cfg.view_heights_m, float)  # (Z,)
        # points (ny, nx, Z, 3) above every cell centre
        pts = np.stack(np.broadcast_arrays(gx[..., None], gy[..., None], heights), -1)
        seen = np.zeros((len(nodes), ny, nx), bool)
        for i, node in enumerate(nodes):
            for cam_cfg in node.cameras:
                cam = CameraGeometry(cam_cfg)
                px, valid = cam.project(pts)
                vis = cam.in_image(px, valid, margin=cfg.image_margin_px).all(-1)
                seen[i] |= vis & _line_of_sight(cam.center[:2], gx, gy, rects, h / 2.0)
        return cls(tuple(n.id for n in nodes), np.array([x0, y0]), h, free, seen)

    def covered(self, points: np.ndarray, live) -> np.ndarray:
        """points (..., 2) world -> (...,) bool: in a cell a live node sees, or not in free space."""
        p = np.asarray(points, float)
        ij = np.floor((p - self.origin) / self.cell).astype(np.int64)
        ny, nx = self.free.shape
        inside = (ij[..., 0] >= 0) & (ij[..., 0] < nx) & (ij[..., 1] >= 0) & (ij[..., 1] < ny)
        ix = np.clip(ij[..., 0], 0, nx - 1)
        iy = np.clip(ij[..., 1], 0, ny - 1)
        idx = [k for k, n in enumerate(self.node_ids) if n in live]
        seen_live = self.seen[idx].any(0) if idx else np.zeros_like(self.free)
        free = inside & self.free[iy, ix]
        return ~free | seen_live[iy, ix]

    def only_seen_by(self, node_id: str) -> np.ndarray:
        """(ny, nx) bool: free cells that ``node_id`` sees and no other node does."""
        k = self.node_ids.index(node_id)
        others = np.delete(self.seen, k, axis=0).any(0) if len(self.node_ids) > 1 else np.zeros_like(self.free)
        return self.free & self.seen[k] & ~others


def _in_free(x: np.ndarray, y: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Points (...) inside one of the free-space rectangles rects (S, 4) [x_min, x_max, y_min, y_max]."""
    out = np.zeros(np.shape(x), bool)
    for x_min, x_max, y_min, y_max in rects:
        out |= (x >= x_min) & (x <= x_max) & (y >= y_min) & (y <= y_max)
    return out


def _line_of_sight(c: np.ndarray, gx: np.ndarray, gy: np.ndarray, rects: np.ndarray, step: float) -> np.ndarray:
    """(ny, nx) bool: the floor segment c (2,) -> cell centre stays in free space.

    Samples c + t (g - c), t in [0, 1], every ``step`` m of the longest segment."""
    dist = float(np.max(np.hypot(gx - c[0], gy - c[1])))
    t = np.linspace(0.0, 1.0, max(int(np.ceil(dist / step)), 1) + 1)  # (T,)
    x = c[0] + t[:, None, None] * (gx - c[0])  # (T, ny, nx)
    y = c[1] + t[:, None, None] * (gy - c[1])
    return _in_free(x, y, rects).all(0)


def path_states(pose: np.ndarray, x_pred: np.ndarray, distance: float, step: float) -> np.ndarray:
    """States (K, 3) along [pose; x_pred] every ``step`` m of arclength up to ``distance``.

    pose (3,) [X, Y, psi], x_pred (M, 3) planned states (M may be 0). Positions are
    interpolated linearly, headings taken from the state a sample lies after; beyond
    the plan's end the last state is extended straight along the last direction of
    travel (psi when the plan does not move).
    """
    pose = np.asarray(pose, float).reshape(3)
    xs = np.vstack([pose[None], np.asarray(x_pred, float).reshape(-1, 3)])
    seg = np.diff(xs[:, :2], axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    s = np.concatenate([[0.0], np.cumsum(seg_len)])  # (M+1,)
    moving = np.nonzero(seg_len > _MIN_STEP_M)[0]
    if len(moving):
        d = seg[moving[-1]] / seg_len[moving[-1]]
    else:
        d = np.array([np.cos(xs[-1, 2]), np.sin(xs[-1, 2])])
    n = max(int(np.ceil(max(distance, 0.0) / step)), 0) + 1
    q = np.linspace(0.0, max(distance, 0.0), n)  # (K,) arclengths
    out = np.empty((n, 3))
    within = q <= s[-1]
    if np.any(within):
        out[within, 0] = np.interp(q[within], s, xs[:, 0])
        out[within, 1] = np.interp(q[within], s, xs[:, 1])
        k = np.clip(np.searchsorted(s, q[within], side="right") - 1, 0, len(xs) - 1)
        out[within, 2] = xs[k, 2]
    beyond = ~within
    out[beyond, 0:2] = xs[-1, :2] + (q[beyond] - s[-1])[:, None] * d
    out[beyond, 2] = xs[-1, 2]
    return out


@dataclass(frozen=True)
class CoverageVerdict:
    """covered: every sampled point of the path is seen by a live node;
    lookahead_m: the arclength checked; uncovered_points: how many samples were not."""

    covered: bool
    lookahead_m: float
    uncovered_points: int


class CoverageGuard:
    """The path check and the creep cap (module docstring)."""

    def __init__(self, cmap: CoverageMap, cfg, robot_length_m: float, robot_width_m: float) -> None:
        self.map = cmap
        self.cfg = cfg
        m = 2.0 * cfg.margin_m
        # border of the inflated footprint, body frame (B, 2)
        self.body = footprint_border_points(robot_length_m + m, robot_width_m + m, cmap.cell)

    def check(self, pose: np.ndarray, x_pred: np.ndarray, speed: float, live) -> CoverageVerdict:
        """Is the path over the distance needed to slow to creep covered by the live nodes?"""
        cfg = self.cfg
        v = abs(float(speed))
        s_b = v * cfg.reaction_time_s + max(v * v - cfg.creep_mps**2, 0.0) / (2.0 * cfg.decel_mps2)
        look = s_b + self.map.cell
        states = path_states(pose, x_pred, look, self.map.cell)  # (K, 3)
        pts = to_world(states, self.body)  # (K, B, 2)
        ok = self.map.covered(pts, live)
        bad = int(np.count_nonzero(~ok))
        return CoverageVerdict(bad == 0, look, bad)

    def cap(self, u0: np.ndarray, u_prev: np.ndarray, dt: float, wheel_rate: float) -> np.ndarray:
        """u0 (4,) with the wheel speeds scaled so that max |v| <= max(creep, max|v_prev| - r dt)."""
        out = np.array(u0, dtype=float, copy=True)
        prev = float(np.max(np.abs(np.asarray(u_prev, float)[:2])))
        v_cap = max(self.cfg.creep_mps, prev - wheel_rate * max(dt, 0.0))
        peak = float(np.max(np.abs(out[:2])))
        if peak > v_cap:
            out[:2] *= v_cap / peak
        return out
