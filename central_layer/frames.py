"""The central layer's view of one node frame, and of fused detections.

`NodeFrame` holds what the CL cores use from one `NodeDetections` message
(times as float seconds, arrays as numpy). `Detections` is a set of
measurements ready for the tracker: one row per object (after cross-node
association and fusion), with the node-level members kept for clock-offset
estimation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from itertools import accumulate
from typing import NamedTuple

import numpy as np

from schemas.skeleton import NUM_JOINTS as J

PERSON, ROBOT = 0, 1
NS = 1e-9


@dataclass(frozen=True)
class NodeFrame:
    """One frame of one node as the central layer sees it (built from a received NodeDetections,
    or in the benches from the edge pipeline's `edge_node.pipeline.EdgeFrame`). P persons,
    V person-views, R robots.

    stamp: capture time on the node's clock (s); arrival: receipt time on the CL clock (s).
    pose (P, 3) [x, y, yaw], pose_cov (P, 3, 3), score (P,),
    view_person (V,) int, view_mean (V, 17, 3), view_cov (V, 17, 3, 3), view_valid (V, 17),
    lidar_mean (P, 17, 3), lidar_cov (P, 17, 3, 3), lidar_valid (P, 17),
    joints (P, 17, 3), joints_valid (P, 17), stature (P,),
    robot_pose (R, 3), robot_pose_cov (R, 3, 3).
    """

    node_id: str
    stamp: float
    arrival: float
    pose: np.ndarray
    pose_cov: np.ndarray
    score: np.ndarray
    view_person: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    view_mean: np.ndarray = field(default_factory=lambda: np.zeros((0, J, 3)))
    view_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, J, 3, 3)))
    view_valid: np.ndarray = field(default_factory=lambda: np.zeros((0, J), bool))
    lidar_mean: np.ndarray | None = None
    lidar_cov: np.ndarray | None = None
    lidar_valid: np.ndarray | None = None
    joints: np.ndarray | None = None
    joints_valid: np.ndarray | None = None
    stature: np.ndarray | None = None
    robot_pose: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    robot_pose_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))

    @property
    def n_persons(self) -> int:
        return int(self.pose.shape[0])

    def select_people(self, keep: np.ndarray) -> "NodeFrame":
        """The frame with only the persons where ``keep (P,)`` is True; their views follow them
        (``view_person`` re-indexed), views of persons not kept (or of no person) are dropped."""
        keep = np.asarray(keep, bool)
        new_index = np.cumsum(keep) - 1
        vp = np.asarray(self.view_person, np.int64)
        vmask = np.zeros(vp.shape[0], bool)
        inside = (vp >= 0) & (vp < keep.shape[0])
        vmask[inside] = keep[vp[inside]]

        def rows(a):
            return None if a is None else a[keep]

        return replace(
            self, pose=self.pose[keep], pose_cov=self.pose_cov[keep], score=self.score[keep],
            view_person=new_index[vp[vmask]], view_mean=self.view_mean[vmask], view_cov=self.view_cov[vmask],
            view_valid=self.view_valid[vmask], lidar_mean=rows(self.lidar_mean), lidar_cov=rows(self.lidar_cov),
            lidar_valid=rows(self.lidar_valid), joints=rows(self.joints), joints_valid=rows(self.joints_valid),
            stature=rows(self.stature),
        )

    @property
    def has_views(self) -> bool:
        return self.joints is not None and self.view_mean.shape[0] > 0

    def with_times(self, stamp: float | None = None, arrival: float | None = None) -> "NodeFrame":
        return replace(
            self,
            stamp=self.stamp if stamp is None else float(stamp),
            arrival=self.arrival if arrival is None else float(arrival),
        )

    @classmethod
    def from_fields(cls, f, stamp: float, arrival: float) -> "NodeFrame":
        """Build from an object with the PLAN.md columnar field names (e.g. `edge_node.pipeline.EdgeFrame`):
        position, position_cov, yaw, yaw_var, score, view_person, view_*, lidar_*, joints, joints_valid,
        stature_m, robot_position, robot_position_cov, robot_yaw, robot_yaw_var."""
        P = int(np.shape(f.position)[0])
        pose = np.zeros((P, 3))
        pose[:, :2] = f.position
        pose[:, 2] = f.yaw
        pose_cov = np.zeros((P, 3, 3))
        pose_cov[:, :2, :2] = f.position_cov
        pose_cov[:, 2, 2] = f.yaw_var
        R = int(np.shape(f.robot_position)[0])
        rpose = np.zeros((R, 3))
        rpose[:, :2] = f.robot_position
        rpose[:, 2] = f.robot_yaw
        rcov = np.zeros((R, 3, 3))
        rcov[:, :2, :2] = f.robot_position_cov
        rcov[:, 2, 2] = f.robot_yaw_var
        return cls(
            node_id=str(f.node_id),
            stamp=float(stamp),
            arrival=float(arrival),
            pose=pose,
            pose_cov=pose_cov,
            score=np.asarray(f.score, float),
            view_person=np.asarray(f.view_person, np.int64),
            view_mean=np.asarray(f.view_mean, float),
            view_cov=np.asarray(f.view_cov, float),
            view_valid=np.asarray(f.view_valid, bool),
            lidar_mean=np.asarray(f.lidar_mean, float),
            lidar_cov=np.asarray(f.lidar_cov, float),
            lidar_valid=np.asarray(f.lidar_valid, bool),
            joints=np.asarray(f.joints, float),
            joints_valid=np.asarray(f.joints_valid, bool),
            stature=np.asarray(f.stature_m, float),
            robot_pose=rpose,
            robot_pose_cov=rcov,
        )

    @classmethod
    def from_message(cls, msg, arrival: float) -> "NodeFrame":
        """Build from a decoded `schemas.messages.NodeDetections` (duck-typed: no wire code here)."""
        return cls(
            node_id=str(msg.node_id),
            stamp=float(msg.header.capture_ns) * NS,
            arrival=float(arrival),
            pose=np.asarray(msg.pose, float),
            pose_cov=np.asarray(msg.pose_cov, float),
            score=np.asarray(msg.score, float),
            view_person=np.asarray(msg.view_index[:, 0], np.int64),
            view_mean=np.asarray(msg.view_mean, float),
            view_cov=np.asarray(msg.view_cov, float),
            view_valid=np.asarray(msg.view_valid, bool),
            lidar_mean=np.asarray(msg.lidar_mean, float),
            lidar_cov=np.asarray(msg.lidar_cov, float),
            lidar_valid=np.asarray(msg.lidar_valid, bool),
            joints=np.asarray(msg.joints, float),
            joints_valid=np.asarray(msg.joints_valid, bool),
            stature=np.asarray(msg.stature_m, float),
            robot_pose=np.asarray(msg.robot_pose, float),
            robot_pose_cov=np.asarray(msg.robot_pose_cov, float),
        )


class Member(NamedTuple):
    """One node's detection that went into a fused detection (for clock estimation).
    A named tuple: a fused instant creates one per node detection, at a fraction of a
    frozen dataclass's construction cost."""

    node_id: str
    stamp: float  # corrected capture time (CL clock, s)
    position: np.ndarray  # (2,)
    cov: np.ndarray  # (2, 2)


class MemberTable(Sequence):
    """The members of a fused instant's N detections (`Detections.members`), built on first use:
    only clock-offset estimation reads them, so a tracker without it never builds them.

    Row r of the node detections (n rows) came from frame node_of[r] (node node_ids[k], corrected
    stamp stamps[k]), has position (n, 2), cov (n, 2, 2) and went into fused detection cid[r];
    count (N,) rows went into each. Item i: the `Member`s of detection i, in row order.
    """

    __slots__ = ("_rows", "_table")

    def __init__(self, node_ids: list[str], stamps: list[float], node_of: np.ndarray, cid: np.ndarray,
                 count: np.ndarray, position: np.ndarray, cov: np.ndarray) -> None:
        self._rows = (node_ids, [float(s) for s in stamps], node_of, cid, count, position, cov)
        self._table: tuple[tuple[Member, ...], ...] | None = None

    def _build(self) -> tuple[tuple[Member, ...], ...]:
        ids, st, node_of, cid, count, position, cov = self._rows
        order = np.argsort(cid, kind="stable")
        pos_r, cov_r = list(position), list(cov)  # the rows' views, made in one pass
        ms = [Member(ids[k], st[k], pos_r[r], cov_r[r]) for r, k in zip(order.tolist(), node_of[order].tolist())]
        ends = list(accumulate(count.tolist()))
        self._table = tuple(tuple(ms[a:b]) for a, b in zip([0] + ends[:-1], ends))
        self._rows = None
        return self._table

    def __len__(self) -> int:
        return len(self._table) if self._table is not None else int(self._rows[4].shape[0])

    def __getitem__(self, i):
        return (self._table if self._table is not None else self._build())[i]

    def __iter__(self):
        return iter(self._table if self._table is not None else self._build())


@dataclass(frozen=True)
class Detections:
    """N fused measurements at one time, for the tracker.

    position (N, 2), position_cov (N, 2, 2), yaw (N,), yaw_var (N,) (inf-free:
    yaw_valid (N,) False where no yaw is usable), cls (N,) uint8 (0 person, 1 robot),
    score (N,), members: per row the node detections fused into it.
    """

    stamp: float
    position: np.ndarray
    position_cov: np.ndarray
    yaw: np.ndarray
    yaw_var: np.ndarray
    yaw_valid: np.ndarray
    cls: np.ndarray
    score: np.ndarray
    members: Sequence[tuple[Member, ...]]  # a tuple, or the `MemberTable` of fuse_frames
    joints: np.ndarray | None = None  # (N, 17, 3) when fused from poses
    joints_valid: np.ndarray | None = None  # (N, 17)

    @property
    def n(self) -> int:
        return int(self.position.shape[0])

    @classmethod
    def empty(cls, stamp: float) -> "Detections":
        return cls(
            float(stamp),
            np.zeros((0, 2)),
            np.zeros((0, 2, 2)),
            np.zeros(0),
            np.zeros(0),
            np.zeros(0, bool),
            np.zeros(0, np.uint8),
            np.zeros(0),
            (),
        )
