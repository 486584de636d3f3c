"""``recorder.scene`` entities as Foxglove's own messages (foxglove-sdk):
SceneUpdate, FrameTransforms and Grid. The only module that builds them.

A yaw psi about z is the quaternion (0, 0, sin(psi/2), cos(psi/2)); an
arrow's x axis points along its pose, so the heading arrow's pose is that
rotation at the track.
"""

from __future__ import annotations

import math

import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    Grid,
    LinePrimitive,
    LinePrimitiveLineType,
    PackedElementField,
    PackedElementFieldNumericType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector2,
    Vector3,
)

from recorder.scene import Entity, FieldGrid

FRAME = "world"


def timestamp(t_ns: int) -> Timestamp:
    return Timestamp(int(t_ns) // 1_000_000_000, int(t_ns) % 1_000_000_000)


def _colour(c) -> Color:
    return Color(r=float(c[0]), g=float(c[1]), b=float(c[2]), a=float(c[3]))


def _yaw(psi: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(psi / 2), w=math.cos(psi / 2))


def _pose(p, psi: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])), orientation=_yaw(psi))


def scene_entity(ent: Entity, t_ns: int) -> SceneEntity:
    lines = []
    for line in ent.lines:
        kind = LinePrimitiveLineType.LineLoop if line.closed else LinePrimitiveLineType.LineStrip
        lines.append(LinePrimitive(type=kind, pose=_pose((0, 0, 0)), thickness=float(line.width),
                                   points=[Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in line.points],
                                   color=_colour(line.colour)))
    return SceneEntity(
        timestamp=timestamp(t_ns), frame_id=FRAME, id=ent.id,
        cubes=[CubePrimitive(pose=_pose(b.center, b.yaw), size=Vector3(x=float(b.size[0]), y=float(b.size[1]),
                                                                      z=float(b.size[2])), color=_colour(b.colour))
               for b in ent.boxes],
        cylinders=[CylinderPrimitive(pose=_pose(c.center), size=Vector3(x=c.diameter, y=c.diameter, z=c.height),
                                     bottom_scale=1.0, top_scale=1.0, color=_colour(c.colour)) for c in ent.cylinders],
        spheres=[SpherePrimitive(pose=_pose(s.center), size=Vector3(x=s.diameter, y=s.diameter, z=s.diameter),
                                 color=_colour(s.colour)) for s in ent.spheres],
        arrows=[ArrowPrimitive(pose=_pose(a.origin, a.yaw), shaft_length=0.8 * a.length, shaft_diameter=0.05,
                               head_length=0.2 * a.length, head_diameter=0.12, color=_colour(a.colour))
                for a in ent.arrows],
        lines=lines,
        texts=[TextPrimitive(pose=_pose(t.position), billboard=True, font_size=14.0, scale_invariant=True,
                             color=_colour(t.colour), text=t.text) for t in ent.texts],
    )


def scene_update(entities: list[Entity], t_ns: int, deleted: list[str] = ()) -> SceneUpdate:
    """The entities (replacing any of the same id) and the deletion of ``deleted`` ids."""
    from foxglove.messages import SceneEntityDeletion, SceneEntityDeletionType

    deletions = [SceneEntityDeletion(timestamp=timestamp(t_ns), type=SceneEntityDeletionType.MatchingId, id=i)
                 for i in deleted]
    return SceneUpdate(deletions=deletions, entities=[scene_entity(e, t_ns) for e in entities])


def bed_transform(pose: np.ndarray, t_ns: int, child: str = "bed") -> FrameTransforms:
    """world -> bed: translation (X, Y, 0), rotation psi about z."""
    return FrameTransforms(transforms=[FrameTransform(
        timestamp=timestamp(t_ns), parent_frame_id=FRAME, child_frame_id=child,
        translation=Vector3(x=float(pose[0]), y=float(pose[1]), z=0.0), rotation=_yaw(float(pose[2])))])


def field_grid_message(grid: FieldGrid, t_ns: int) -> Grid:
    """The field as a float32 Grid, row-major from the origin (x along columns)."""
    rows, cols = grid.values.shape
    return Grid(timestamp=timestamp(t_ns), frame_id=FRAME, pose=_pose((grid.origin[0], grid.origin[1], 0.01)),
                column_count=cols, cell_size=Vector2(x=grid.cell, y=grid.cell), row_stride=4 * cols, cell_stride=4,
                fields=[PackedElementField(name="omega", offset=0, type=PackedElementFieldNumericType.Float32)],
                data=np.ascontiguousarray(grid.values, "<f4").tobytes())
