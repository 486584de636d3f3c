"""What the visual channels show, as plain numpy: the pure core shared by the
Foxglove conversion (``recorder.foxglove_msgs``) and the PNG renderer
(``recorder.render``), so a picture drawn by our code shows exactly the
entities Foxglove shows. No I/O, no clock, no Foxglove import.

World frame ``world`` (z up, x along the first corridor), SI units. An
entity is a list of primitives sharing an id; colours are RGBA in [0, 1].

- site: hallway floor rectangles (boxes 1 cm thick); per camera its ground
  footprint (the image corners back-projected onto z = 0, clipped at
  ``FRUSTUM_RANGE_M``) as a closed line, and the frustum edges from the
  camera centre to those corners; coloured by the node's coverage state.
- tracks: a cylinder per person track (confirmed opaque, tentative faint), a
  box per robot track, an arrow along the heading of length |v|, the id.
- bed: the footprint box at the reported pose; plan: the predicted states.
- truth: a small sphere at every true person position (sim runs).
- field: the personal-space field (paper eq. 14) of the person tracks on a
  grid over the hallway's bounding box, max over people, in [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from central_layer.planning.ps_field import PersonalSpaceField

FRUSTUM_RANGE_M = 8.0
PERSON_HEIGHT_M = 1.7
PERSON_RADIUS_M = 0.25
FIELD_CELL_M = 0.1

COVERAGE_COLOUR = {"ok": (0.1, 0.7, 0.2, 0.9), "silent": (0.95, 0.6, 0.1, 0.9), "gone": (0.85, 0.1, 0.1, 0.9)}
UNKNOWN_COLOUR = (0.4, 0.4, 0.9, 0.9)


@dataclass(frozen=True)
class Box:
    center: np.ndarray  # (3,)
    size: np.ndarray  # (3,)
    yaw: float
    colour: tuple[float, float, float, float]


@dataclass(frozen=True)
class Cylinder:
    center: np.ndarray  # (3,) centre of the cylinder
    diameter: float
    height: float
    colour: tuple[float, float, float, float]


@dataclass(frozen=True)
class Sphere:
    center: np.ndarray  # (3,)
    diameter: float
    colour: tuple[float, float, float, float]


@dataclass(frozen=True)
class Arrow:
    origin: np.ndarray  # (3,)
    yaw: float
    length: float
    colour: tuple[float, float, float, float]


@dataclass(frozen=True)
class Line:
    points: np.ndarray  # (N, 3)
    colour: tuple[float, float, float, float]
    closed: bool = False
    width: float = 0.03


@dataclass(frozen=True)
class Text:
    position: np.ndarray  # (3,)
    text: str
    colour: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)


@dataclass
class Entity:
    id: str
    boxes: list[Box] = field(default_factory=list)
    cylinders: list[Cylinder] = field(default_factory=list)
    spheres: list[Sphere] = field(default_factory=list)
    arrows: list[Arrow] = field(default_factory=list)
    lines: list[Line] = field(default_factory=list)
    texts: list[Text] = field(default_factory=list)


@dataclass(frozen=True)
class FieldGrid:
    """Values ``(rows, cols)`` float32 in [0, 1]; cell (r, c) covers
    ``[x0 + c*cell, x0 + (c+1)*cell) x [y0 + r*cell, ...)``."""

    origin: tuple[float, float]
    cell: float
    values: np.ndarray


def _v(*xs: float) -> np.ndarray:
    return np.array(xs, dtype=float)


def camera_ground_footprint(camera, max_range: float = FRUSTUM_RANGE_M) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre ``(3,)`` and the image corners on the ground ``(4, 3)``.

    Ray of pixel (u, v): d = R_wc K^-1 [u, v, 1]^T; it meets z = 0 at
    C + s d with s = -C_z / d_z (d_z < 0). A ray that does not descend, or
    meets the ground beyond ``max_range`` (horizontal), ends at that range.
    """
    K_inv = np.linalg.inv(camera.K())
    R_wc = camera.R_wc()
    C = camera.center()
    w, h = camera.resolution
    corners = []
    for u, v in ((0, 0), (w, 0), (w, h), (0, h)):
        d = R_wc @ (K_inv @ _v(u, v, 1.0))
        s = -C[2] / d[2] if d[2] < -1e-9 else np.inf
        horiz = math.hypot(d[0], d[1])
        s = min(s, max_range / horiz if horiz > 1e-9 else s)
        p = C + s * d
        corners.append(p if np.isfinite(p).all() else C)
    return C, np.array(corners)


def site_entities(site, coverage: dict[str, str] | None = None) -> list[Entity]:
    """Hallway floor and, per node, its cameras' footprints and frustums."""
    coverage = coverage or {}
    floor = Entity("site/hallway")
    for seg in site.hallway.segments:
        floor.boxes.append(Box(_v((seg.x_min + seg.x_max) / 2, (seg.y_min + seg.y_max) / 2, -0.005),
                               _v(seg.x_max - seg.x_min, seg.y_max - seg.y_min, 0.01), 0.0, (0.85, 0.85, 0.85, 1.0)))
    out = [floor]
    for node in site.nodes:
        colour = COVERAGE_COLOUR.get(coverage.get(node.id, ""), UNKNOWN_COLOUR)
        ent = Entity(f"site/node/{node.id}")
        for cam in node.cameras:
            C, ground = camera_ground_footprint(cam)
            ground = ground.copy()
            ground[:, 2] = np.maximum(ground[:, 2], 0.02)
            ent.lines.append(Line(ground, colour, closed=True))
            for p in ground:
                ent.lines.append(Line(np.stack([C, p]), colour[:3] + (0.35,), width=0.01))
            ent.spheres.append(Sphere(C, 0.15, colour))
        top = max((c.position[2] for c in node.cameras), default=3.0)
        xy = np.mean([c.position[:2] for c in node.cameras], axis=0) if node.cameras else _v(0, 0)
        ent.texts.append(Text(_v(xy[0], xy[1], top + 0.3), f"{node.id}: {coverage.get(node.id, '?')}"))
        out.append(ent)
    return out


def track_entities(track_id: np.ndarray, track_class: np.ndarray, state: np.ndarray, confirmed: np.ndarray,
                   *, robot_class: int = 1) -> list[Entity]:
    """One entity per track; ``state`` rows ``[x, y, yaw, v, omega]`` (K, 5)."""
    out = []
    for tid, cls, s, ok in zip(track_id, track_class, state, confirmed):
        x, y, yaw, v = (float(s[0]), float(s[1]), float(s[2]), float(s[3]))
        alpha = 0.9 if ok else 0.3
        ent = Entity(f"track/{int(tid)}")
        if int(cls) == robot_class:
            ent.boxes.append(Box(_v(x, y, 0.4), _v(2.0, 1.0, 0.8), yaw, (0.5, 0.3, 0.8, alpha)))
        else:
            ent.cylinders.append(Cylinder(_v(x, y, PERSON_HEIGHT_M / 2), 2 * PERSON_RADIUS_M, PERSON_HEIGHT_M,
                                          (0.15, 0.45, 0.9, alpha)))
        ent.arrows.append(Arrow(_v(x, y, 0.05), yaw, max(0.3, abs(v)), (0.9, 0.2, 0.2, alpha)))
        ent.texts.append(Text(_v(x, y, PERSON_HEIGHT_M + 0.2), f"{int(tid)}{'' if ok else '?'}"))
        out.append(ent)
    return out


def bed_entity(pose: np.ndarray, length: float, width: float, mode: str = "") -> Entity:
    """The bed's footprint at ``pose`` = [X, Y, psi]."""
    colour = {"estop": (0.9, 0.1, 0.1, 0.8), "stopping": (0.95, 0.6, 0.1, 0.8)}.get(mode, (0.2, 0.2, 0.2, 0.8))
    ent = Entity("bed")
    ent.boxes.append(Box(_v(pose[0], pose[1], 0.3), _v(length, width, 0.6), float(pose[2]), colour))
    ent.texts.append(Text(_v(pose[0], pose[1], 0.9), f"bed {mode}"))
    return ent


def plan_entity(x_pred: np.ndarray) -> Entity:
    """The MPC's predicted states ``(M, 3)`` as a line at 5 cm."""
    ent = Entity("plan")
    if len(x_pred):
        pts = np.column_stack([x_pred[:, 0], x_pred[:, 1], np.full(len(x_pred), 0.05)])
        ent.lines.append(Line(pts, (0.1, 0.6, 0.1, 1.0), width=0.05))
    return ent


def truth_entity(position: np.ndarray) -> Entity:
    """The true people ``(P, 2)`` as small grey spheres at 1 m."""
    ent = Entity("truth")
    for p in position:
        ent.spheres.append(Sphere(_v(p[0], p[1], 1.0), 0.2, (0.3, 0.3, 0.3, 0.6)))
    return ent


def hallway_bounds(site, margin: float = 0.5) -> tuple[float, float, float, float]:
    segs = site.hallway.segments
    return (min(s.x_min for s in segs) - margin, max(s.x_max for s in segs) + margin,
            min(s.y_min for s in segs) - margin, max(s.y_max for s in segs) + margin)


def field_grid(site, humans: np.ndarray, cell: float = FIELD_CELL_M) -> FieldGrid:
    """max over humans ``(H, 3)`` of Omega (eq. 14) on the hallway's bounding box."""

    x0, x1, y0, y1 = hallway_bounds(site)
    cols, rows = int(math.ceil((x1 - x0) / cell)), int(math.ceil((y1 - y0) / cell))
    values = np.zeros((rows, cols), np.float32)
    if len(humans):
        gx = x0 + (np.arange(cols) + 0.5) * cell
        gy = y0 + (np.arange(rows) + 0.5) * cell
        X, Y = np.meshgrid(gx, gy)
        points = np.column_stack([X.ravel(), Y.ravel()])[None]  # (1, M, 2)
        ps = site.ps_field
        omega, _ = PersonalSpaceField(ps.s_xx, ps.s_yy, ps.k).value_grad(points, np.asarray(humans, float)[None])
        values = omega[0].max(axis=0).reshape(rows, cols).astype(np.float32)
    return FieldGrid((x0, y0), cell, values)
