"""Association of LiDAR clusters to image detections, and LiDAR joint constraints.

Association (by projection): every cluster's points are projected into each
camera that saw person p; inside[k, p] is the best fraction of cluster k's
points inside one of p's boxes. A pair (k, p) is admissible if inside >=
`min_inside` and the cluster centroid lies within `gate` (horizontal) of the
camera-only estimate of p (boxes contain whatever is behind the person).
Clusters and people are matched by linear_sum_assignment on
cost = (1 - inside) + dist / gate. A cluster that is admissible for several
people (two people walking close merge into one cluster) is split: its points
go to the nearest of those people.

Joint constraints: for the torso and head joints j of person p the points of
its cluster within `band_half` of the joint's height z_j form a band; with
its horizontal centroid q, the range direction u = (q - o)_xy / |.| and the
body's half thickness behind the seen surface (`surface_offset`), the body
centre at that height lies at q + surface_offset u; the band's points
give the body surface's depth profile across the ray, a line depth = a + b lat
(least squares; b = 0 for narrow bands), evaluated at the lateral position
lat_j of the joint's camera start x0_j (cameras are precise across the ray):

    mu_Lj = [q_xy + (b lat_j + surface_offset) u + lat_j u_perp, z0_j],
    Sigma_Lj = R_u diag(s_range^2, s_lateral^2, s_vertical^2) R_u^T,  R_u = [u, u_perp, e_z]

precise along the LiDAR ray, loose across it and vertically: exactly the
direction in which the camera's back-projection is weak.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.optimize import linear_sum_assignment

from edge_node.camera import CameraGeometry
from edge_node.lidar.cluster import Clusters
from schemas.config.perception import LidarPerceptionConfig
from schemas.skeleton import NUM_JOINTS

# joints that get LiDAR constraints and their offset scale (head centre is smaller)
LIDAR_JOINTS = np.array([0, 1, 2, 3, 4, 5, 6, 11, 12])
_PARTNER = np.array([0, 2, 1, 4, 3, 6, 5, 8, 7])  # position of each one's left/right twin in LIDAR_JOINTS
_OFFSET_SCALE = np.array([0.8, 0.8, 0.8, 0.8, 0.8, 1.0, 1.0, 1.0, 1.0])
_RANGE_SCALE = np.array([2.0, 2.0, 2.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0])
# a detection box grown by this fraction of its width / height on each side (keypoint boxes are
# tight, the LiDAR sees the clothes and the arms' swing)
_BOX_GROW = 0.05
# a cluster wider than this many person extents is a wall, a bed or a group: it is matched to no one
_MAX_EXTENT_FACTOR = 2.0
# assignment cost of an inadmissible (cluster, person) pair: above any admissible cost (<= 2)
_FORBIDDEN_COST = 1e6
# the surface slope b of a band needs this many points spread over at least this lateral sd (m);
# it is clipped to +-_MAX_SLOPE (a body surface at most ~63 deg to the ray)
_SLOPE_MIN_POINTS = 4
_SLOPE_MIN_SPREAD_M = 0.05
_MAX_SLOPE = 2.0
_TINY = 1e-9  # guards divisions by zero lengths (m) and variances (m^2)


def associate_points(
    points: np.ndarray,
    clusters: Clusters,
    cameras: list[CameraGeometry],
    view_person: np.ndarray,
    view_camera: np.ndarray,
    view_bbox: np.ndarray,
    person_xy: np.ndarray,
    cfg: LidarPerceptionConfig,
) -> np.ndarray:
    """-> point_person (N,) in 0..P-1 or -1. view_bbox (V, 4) distorted pixels; person_xy (P, 2)."""
    n = points.shape[0]
    p = person_xy.shape[0]
    out = np.full(n, -1, dtype=np.int64)
    if clusters.k == 0 or p == 0:
        return out
    inside = _inside_fractions(points, clusters, cameras, view_person, view_camera, view_bbox, p)
    cxy = clusters.centroid
    dist = np.hypot(cxy[:, None, 0] - person_xy[None, :, 0], cxy[:, None, 1] - person_xy[None, :, 1])  # (K, P)
    admissible = (inside >= cfg.assoc_min_inside) & (dist <= cfg.assoc_gate_m)
    admissible &= (clusters.extent <= _MAX_EXTENT_FACTOR * cfg.max_person_extent_m)[:, None]
    cost = np.where(admissible, (1.0 - inside) + dist / cfg.assoc_gate_m, _FORBIDDEN_COST)
    for r, people in _cluster_owners(cost, admissible, dist).items():
        idx = np.flatnonzero(clusters.labels == r)
        if len(people) == 1:
            if clusters.extent[r] <= cfg.max_person_extent_m:
                out[idx] = people[0]
            continue
        d = np.linalg.norm(points[idx, None, :2] - person_xy[None, people, :], axis=-1)
        out[idx] = np.asarray(people)[np.argmin(d, axis=1)]
    return out


def _inside_fractions(points: np.ndarray, clusters: Clusters, cameras: list[CameraGeometry],
                      view_person: np.ndarray, view_camera: np.ndarray, view_bbox: np.ndarray, p: int) -> np.ndarray:
    """inside (K, P): the largest fraction of cluster k's points that project into one of person p's
    (grown) boxes, over the cameras that saw p."""
    k = clusters.k
    inside = np.zeros((k, p))
    labels = clusters.labels
    sel = labels >= 0
    lab = labels[sel]
    member = np.zeros((lab.size, k))  # (N_sel, K) one-hot cluster membership
    member[np.arange(lab.size), lab] = 1.0
    for ci, cam in enumerate(cameras):
        vs = np.flatnonzero(view_camera == ci)
        if vs.size == 0:
            continue
        px, ok = cam.project(points[sel])
        # hit (N_sel, Vc): point inside view v's box grown by 5 % on each side
        x0, y0, x1, y1 = (view_bbox[vs, c][None, :] for c in range(4))
        mx, my = _BOX_GROW * (x1 - x0), _BOX_GROW * (y1 - y0)
        u, w = px[:, 0:1], px[:, 1:2]
        hit = ok[:, None] & (u >= x0 - mx) & (u <= x1 + mx) & (w >= y0 - my) & (w <= y1 + my)
        frac = (member.T @ hit) / np.maximum(clusters.count, 1)[:, None]  # (K, Vc)
        np.maximum.at(inside.T, view_person[vs], frac.T)
    return inside


def _cluster_owners(cost: np.ndarray, admissible: np.ndarray, dist: np.ndarray) -> dict[int, list[int]]:
    """cost, admissible, dist (K, P) -> {cluster: its people}: one person per cluster by
    linear_sum_assignment, then every person left over joins the nearest admissible matched cluster
    (two people walking close merge into one cluster)."""
    rows, cols = linear_sum_assignment(cost)
    owner = {}  # cluster -> list of people
    matched_people = set()
    for r, c in zip(rows, cols):
        if admissible[r, c]:
            owner[r] = [c]
            matched_people.add(c)
    for pp in range(cost.shape[1]):  # people merged into an already matched cluster
        if pp in matched_people:
            continue
        cands = [r for r in owner if admissible[r, pp]]
        if cands:
            best = min(cands, key=lambda r: dist[r, pp])
            owner[best].append(pp)
    return owner


class _Bands(NamedTuple):
    """The (point, joint of its owner) pairs of one frame: M owned points, J = len(LIDAR_JOINTS).

    q (M, 3) the points, who (M,) their person, wgt (M, J) 1 where the point lies in the joint's
    height band, cell (M * J,) the (person, joint) bin of each pair, cnt (P, J) points per band."""

    q: np.ndarray
    who: np.ndarray
    wgt: np.ndarray
    cell: np.ndarray
    cnt: np.ndarray

    def per_cell(self, values: np.ndarray) -> np.ndarray:
        """sum over each band's points of values (M, J) -> (P, J)."""
        p, nj = self.cnt.shape
        return np.bincount(self.cell, weights=(self.wgt * values).ravel(), minlength=p * nj).reshape(p, nj)


def _bands(points: np.ndarray, point_person: np.ndarray, mid0: np.ndarray, band_half: float) -> _Bands | None:
    """Every (point, joint of its owner) pair inside the joint's height band (mid0 (P, J, 3) the
    left/right midpoints of the start's joints), all people at once; None without owned points."""
    p, nj = mid0.shape[:2]
    own = point_person >= 0
    q = points[own]
    if q.shape[0] == 0:
        return None
    who = point_person[own]  # (M,)
    inband = np.abs(q[:, None, 2] - mid0[who, :, 2]) <= band_half  # (M, J)
    wgt = inband.astype(float)
    cell = (who[:, None] * nj + np.arange(nj)[None, :]).ravel()  # (person, joint) bin of each pair
    b = _Bands(q, who, wgt, cell, np.zeros((p, nj)))
    return b._replace(cnt=b.per_cell(np.ones_like(wgt)))


def _surface_slope(bd: _Bands, cxy: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Slope b (P, J) of each band's surface line depth = a + b lat (least squares over the band's
    points about their centroid cxy (P, J, 2), depth along u, lat along v (P, J, 2)); 0 for narrow bands."""
    q, who, cnt = bd.q, bd.who, bd.cnt
    # dep = rel . u, lat = rel . v with rel = q_xy - c_xy, as (M, J) planes per coordinate
    # (no reduction over a length-2 axis)
    rx = q[:, None, 0] - cxy[who, :, 0]  # (M, J)
    ry = q[:, None, 1] - cxy[who, :, 1]
    uw, vw = u[who], v[who]  # (M, J, 2)
    dep = rx * uw[..., 0] + ry * uw[..., 1]
    lat = rx * vw[..., 0] + ry * vw[..., 1]
    slat2 = bd.per_cell(lat * lat)
    spread = np.sqrt(slat2 / np.maximum(cnt, 1))
    wide = (cnt >= _SLOPE_MIN_POINTS) & (spread >= _SLOPE_MIN_SPREAD_M)
    b = np.where(wide, bd.per_cell(lat * dep) / np.maximum(slat2, _TINY), 0.0)
    return np.clip(b, -_MAX_SLOPE, _MAX_SLOPE)


def _ray_covariance(u: np.ndarray, v: np.ndarray, cfg: LidarPerceptionConfig) -> np.ndarray:
    """Sigma = R_u diag(s_r^2, s_l^2, s_v^2) R_u^T with R_u = [u, u_perp, e_z] (P, J, 3, 3): the
    horizontal block s_r^2 u u^T + s_l^2 v v^T, s_v^2 vertically, no horizontal-vertical coupling."""
    sr2 = (cfg.sigma_range_m * _RANGE_SCALE) ** 2  # (J,)
    sl2 = cfg.sigma_lateral_m**2
    S = np.zeros(u.shape[:2] + (3, 3))
    for a in range(2):
        for b in range(2):
            S[..., a, b] = sr2 * u[..., a] * u[..., b] + sl2 * v[..., a] * v[..., b]
    S[..., 2, 2] = cfg.sigma_vertical_m**2
    return S


def lidar_constraints(
    points: np.ndarray,
    point_person: np.ndarray,
    n_persons: int,
    origin: np.ndarray,
    joints_init: np.ndarray,
    cfg: LidarPerceptionConfig,
    min_band_points: int = 2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """LiDAR joint constraints (see module docstring).

    points (N, 3), point_person (N,), joints_init (P, 17, 3) the camera start ->
    (lidar_mean (P, 17, 3), lidar_cov (P, 17, 3, 3), lidar_valid (P, 17)).

    The depth of a joint comes from the LiDAR surface line at the joint's lateral position,
    so left/right pairs get the LiDAR's own view of their relative depth (the body's yaw),
    never a copy of the camera start's.
    """
    p = int(n_persons)
    mean = np.zeros((p, NUM_JOINTS, 3))
    cov = np.broadcast_to(np.eye(3), (p, NUM_JOINTS, 3, 3)).copy()
    valid = np.zeros((p, NUM_JOINTS), dtype=bool)
    if p == 0 or points.shape[0] == 0:
        return mean, cov, valid
    x0 = joints_init[:, LIDAR_JOINTS]  # (P, J, 3)
    bd = _bands(points, point_person, 0.5 * (x0 + x0[:, _PARTNER]), cfg.band_half_m)
    if bd is None:
        return mean, cov, valid
    good = bd.cnt >= min_band_points
    if not good.any():
        return mean, cov, valid
    cxy = np.stack([bd.per_cell(np.broadcast_to(bd.q[:, None, k], bd.wgt.shape)) for k in range(2)], -1)
    cxy /= np.maximum(bd.cnt, 1)[..., None]  # (P, J, 2)
    u = cxy - origin[None, None, :2]
    u /= np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), _TINY)
    v = np.stack([-u[..., 1], u[..., 0]], -1)
    b = _surface_slope(bd, cxy, u, v)
    lat_j = np.sum((x0[..., :2] - cxy) * v, -1)  # (P, J)
    depth_j = b * lat_j + cfg.surface_offset_m * _OFFSET_SCALE[None]
    mu = np.concatenate([cxy + depth_j[..., None] * u + lat_j[..., None] * v, x0[..., 2:3]], -1)
    mean[:, LIDAR_JOINTS] = np.where(good[..., None], mu, 0.0)
    cov[:, LIDAR_JOINTS] = np.where(good[..., None, None], _ray_covariance(u, v, cfg), np.eye(3))
    valid[:, LIDAR_JOINTS] = good
    return mean, cov, valid
