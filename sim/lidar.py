"""Simulated sparse LiDAR: ray casting against body capsules, the floor and the walls.

Scan patterns (`LidarConfig.pattern`):
- "spinning": `beams` beams evenly spread over `vfov_deg`, one ray every
  `h_res_deg` of azimuth over 360 deg (16-beam-like); the azimuth grid starts
  at a random phase each scan.
- "non_repetitive": a rosette (Livox-like) of `nr_points` rays inside a cone of
  `nr_fov_deg` about the sensor's forward axis; the rosette turns between
  scans, so successive scans cover different directions.

For each ray d from origin o the range is the first hit of
- the floor z = 0 (t = -o_z / d_z) and the ceiling z = `ceiling_m`,
- the hallway's walls: the ray's exit from the union of free-space rectangles,
- a body capsule (a, b, radius): approximate hit at t = s L - sqrt(r^2 - dist^2)
  with dist, s the closest approach of the ray segment to the capsule axis
  (exact for spheres and for capsules seen side-on),
then Gaussian range noise (`range_noise_m`, 2 cm). Rays without a return
within `max_range_m` give no point.
"""

from __future__ import annotations

import numpy as np

from edge_node.lidar.scan import LidarScan
from schemas.config.sensors import LidarConfig
from sim.detector_noise import SimFrame
from sim.skeleton import body_capsules, segment_distance


def scan_directions(cfg: LidarConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """World ray directions (N, 3), ring (N,) and the angular step (rad) of one scan."""
    if cfg.pattern == "spinning":
        el = np.radians(np.linspace(cfg.vfov_deg[0], cfg.vfov_deg[1], cfg.beams))
        step = np.radians(cfg.h_res_deg)
        az = np.arange(0.0, 2 * np.pi, step) + rng.uniform(0.0, step)
        e, a = np.meshgrid(el, az, indexing="ij")
        d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
        ring = np.repeat(np.arange(cfg.beams), az.size)
    else:
        n = cfg.nr_points
        k = np.arange(n)
        rot = rng.uniform(0.0, 2 * np.pi)
        half = np.radians(cfg.nr_fov_deg) / 2.0
        # rosette r(phi) = half |sin(7 phi / 3)|, densely sampled with a turning offset
        phi = k * (2 * np.pi * 3.0 / n) * 7.0 + rot
        off = half * np.abs(np.sin(7.0 / 3.0 * phi))
        d = np.stack([np.cos(off), np.sin(off) * np.cos(phi + rot), np.sin(off) * np.sin(phi + rot)], -1)
        ring = np.full(n, -1)
        step = half * 2 / np.sqrt(n)
    return d @ cfg.R_wl().T, ring, float(step)


def _exit_union(o: np.ndarray, d: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Ray parameter (N,) where rays from o (3,) along d (N, 3) leave the union of
    rectangles rects (M, 4) [x0, x1, y0, y1] (inf if never)."""
    n = d.shape[0]
    t = np.zeros(n)
    dx = np.where(np.abs(d[:, 0]) > 1e-12, d[:, 0], 1e-12)
    dy = np.where(np.abs(d[:, 1]) > 1e-12, d[:, 1], 1e-12)
    alive = np.ones(n, dtype=bool)
    for _ in range(rects.shape[0] + 1):
        px = o[0] + (t + 1e-6) * d[:, 0]
        py = o[1] + (t + 1e-6) * d[:, 1]
        best = np.full(n, -np.inf)
        for x0, x1, y0, y1 in rects:
            inside = (px >= x0) & (px <= x1) & (py >= y0) & (py <= y1)
            tx = np.where(d[:, 0] > 0, (x1 - o[0]) / dx, (x0 - o[0]) / dx)
            ty = np.where(d[:, 1] > 0, (y1 - o[1]) / dy, (y0 - o[1]) / dy)
            best = np.where(inside, np.maximum(best, np.minimum(tx, ty)), best)
        moved = alive & np.isfinite(best) & (best > t + 1e-9)
        alive &= moved | ~np.isfinite(best)
        t = np.where(moved, best, t)
        alive &= moved
        if not alive.any():
            break
    return t


class SimLidar:
    """One simulated LiDAR in a hallway (rects (M, 4) [x0, x1, y0, y1] of free space)."""

    def __init__(self, cfg: LidarConfig, rects: np.ndarray, rng: np.random.Generator, ceiling_m: float = 3.2):
        self.cfg = cfg
        self.rects = np.asarray(rects, dtype=float).reshape(-1, 4)
        self.rng = rng
        self.ceiling = ceiling_m
        self.origin = cfg.origin()

    def scan(self, frame: SimFrame, stamp: float) -> LidarScan:
        cfg = self.cfg
        o = self.origin
        d, ring, step = scan_directions(cfg, self.rng)
        dz = d[:, 2]
        t_floor = np.where(dz < -1e-9, -o[2] / np.where(dz < -1e-9, dz, -1.0), np.inf)
        t_ceil = np.where(dz > 1e-9, (self.ceiling - o[2]) / np.where(dz > 1e-9, dz, 1.0), np.inf)
        t = np.minimum(np.minimum(t_floor, t_ceil), _exit_union(o, d, self.rects) if self.rects.size else np.inf)
        t = np.minimum(t, cfg.max_range_m + 1.0)
        joints = np.asarray(frame.joints, dtype=float)
        if joints.shape[0]:
            t = self._hit_bodies(o, d, t, joints, np.asarray(frame.stature, dtype=float))
        ok = t <= cfg.max_range_m
        rng_noisy = t[ok] + self.rng.normal(0.0, cfg.range_noise_m, int(ok.sum()))
        pts = o + d[ok] * rng_noisy[:, None]
        return LidarScan(points=pts, ring=ring[ok], origin=o.copy(), stamp=stamp, angular_step_rad=step)

    def _hit_bodies(self, o: np.ndarray, d: np.ndarray, t: np.ndarray, joints: np.ndarray,
                    stature: np.ndarray) -> np.ndarray:
        """Ranges t (N,) shortened by the first body-capsule hit of each ray o + t d.

        Three culling stages, each conservative, so that the exact segment / capsule
        distance runs only on (ray, capsule) pairs that can hit:
        1. person: the ray crosses the person's bounding vertical cylinder (radius <= 0.7 m
           about the hip centre) before its current end;
        2. capsule: the ray's segment passes within the capsule's bounding sphere, centre
           c = (a + b) / 2, radius |b - a| / 2 + r:  |w|^2 - (w.d)^2 < rho^2 for w = c - o,
           with -rho < w.d < t + rho (d unit);
        3. exact: closest approach of the ray segment to the capsule axis (`segment_distance`),
           hit at t = s L - sqrt(r^2 - dist^2).
        """
        cfg = self.cfg
        a, b, r = body_capsules(joints, stature)  # (P, K, 3), (P, K)
        length = np.minimum(t, cfg.max_range_m)  # (N,)
        # 1. along = (c - o)_xy . d_xy / |d_xy|^2 (ray parameter of the closest horizontal
        #    approach), perp^2 = |c - o|_xy^2 - ((c - o)_xy . d_xy)^2 / |d_xy|^2
        #    The person's bounding cylinder: radius R_p = min(0.7, max_k |a_k, b_k - centre|_xy + r_k),
        #    heights [z_lo, z_hi] of the capsules; the ray must cross it before its end and at a
        #    height inside it: z = o_z + d_z t for t in along +- sqrt(R_p^2 - perp^2) / |d_xy|.
        centre = 0.5 * (joints[:, 11, :2] + joints[:, 12, :2])  # (P, 2)
        ends = np.concatenate([a, b], axis=1)  # (P, 2K, 3)
        r2 = np.concatenate([r, r], axis=1)
        rad_p = np.minimum(0.7, np.max(np.linalg.norm(ends[..., :2] - centre[:, None], axis=-1) + r2, axis=1))
        z_lo = np.min(ends[..., 2] - r2, axis=1)
        z_hi = np.max(ends[..., 2] + r2, axis=1)
        rel = centre - o[:2]  # (P, 2)
        dd = np.maximum(d[:, 0] ** 2 + d[:, 1] ** 2, 1e-12)  # (N,)
        sd = np.sqrt(dd)
        dot = d[:, :2] @ rel.T  # (N, P)
        along = dot / dd[:, None]
        perp2 = np.sum(rel * rel, 1)[None, :] - dot * along
        cand = (perp2 < rad_p**2) & (along > 0) & (along < t[:, None] + rad_p / sd[:, None])
        half = np.sqrt(np.maximum(rad_p**2 - perp2, 0.0)) / sd[:, None]  # (N, P) window half-length in t
        zc = o[2] + d[:, 2:3] * along
        dzw = np.abs(d[:, 2:3]) * half
        cand &= (zc - dzw <= z_hi) & (zc + dzw >= z_lo)
        # 2. bounding spheres, person by person: proj = (c_k - o) . d (d unit), dist^2 = |c_k - o|^2 - proj^2
        wk = 0.5 * (a + b) - o  # (P, K, 3)
        rho = 0.5 * np.linalg.norm(b - a, axis=-1) + r  # (P, K)
        w2 = np.sum(wk * wk, -1)
        dn = d / np.linalg.norm(d, axis=1, keepdims=True)
        rays, ppl, caps = [], [], []
        for p_ in np.flatnonzero(cand.any(axis=0)):
            ri = np.flatnonzero(cand[:, p_])
            proj = dn[ri] @ wk[p_].T  # (R, K)
            hit = (w2[p_] - proj * proj < rho[p_] ** 2) & (proj > -rho[p_]) & (proj < length[ri, None] + rho[p_])
            mi, ki = np.nonzero(hit)
            rays.append(ri[mi])
            ppl.append(np.full(mi.size, p_))
            caps.append(ki)
        if not rays or not sum(x.size for x in rays):
            return t
        rl, pl, ki = np.concatenate(rays), np.concatenate(ppl), np.concatenate(caps)
        # 3. exact closest approach on the surviving (ray, capsule) pairs (L,)
        seg_len = length[rl]
        seg_end = o + d[rl] * seg_len[:, None]  # (L, 3)
        dist, s_, _ = segment_distance(o[None], seg_end, a[pl, ki], b[pl, ki])
        rad = r[pl, ki]
        hit_t = np.where(dist < rad, s_ * seg_len - np.sqrt(np.maximum(rad**2 - dist**2, 0.0)), np.inf)
        np.minimum.at(t, rl, np.where(hit_t > 0.05, hit_t, np.inf))
        return t
