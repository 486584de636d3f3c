"""The messages of the wire contract (DESIGN.md section 3).

Every message is a frozen pydantic model with a :class:`Header`. Arrays are
numpy fields declared with :func:`schemas.arrays.Array`; absent data is a
``False`` in a ``*_valid`` mask with a finite fill (0), never NaN. Letters in
shapes are dimensions shared by the fields of one message:

- ``P`` persons, ``V`` person-views (one per person per camera that saw it),
  ``C`` cameras of a node, ``R`` robots (NodeDetections);
- ``K`` tracks (Tracks); ``N`` control steps, ``M`` predicted states (PlanCommand);
  ``P`` people (WorldTruth).

Versioning: ``VERSION`` is "major.minor". A newer minor version may add
fields, which older readers ignore; a different major version is rejected.
"""

from __future__ import annotations

import functools
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, model_validator

from schemas.arrays import Array, ArraySpec
from schemas.codec import ARRAYS_KEY, ArrayBlock, Layout
from schemas.skeleton import NUM_JOINTS as J

# int64 fields: a required stamp, or a counter that starts at 0.
Stamp = Field(ge=0, le=2**63 - 1)
Count = Field(0, ge=0, le=2**63 - 1)


class Header(BaseModel):
    """Who sent a message, when its data was sensed and when it was sent.

    ``capture_ns``: when the data was sensed (the oldest sensing time the
    message depends on), in the sender's clock, int64 ns since the epoch.
    ``send_ns``: when the publisher put it on the bus. ``schema``, ``version``,
    ``source``, ``seq`` and ``send_ns`` are stamped by the publisher.
    """

    model_config = ConfigDict(frozen=True, extra="ignore", populate_by_name=True)

    schema_name: str = Field("", alias="schema")
    version: str = ""
    source: str = ""
    seq: int = Field(0, ge=0, le=2**63 - 1)
    capture_ns: int = Field(0, ge=0, le=2**63 - 1)
    send_ns: int = Field(0, ge=0, le=2**63 - 1)


QoS = Literal["perception", "command", "state"]


class Message(BaseModel):
    """Base of every wire message: a header and shape-consistent arrays."""

    model_config = ConfigDict(frozen=True, extra="ignore", allow_inf_nan=False, arbitrary_types_allowed=True)

    SCHEMA: ClassVar[str] = ""
    VERSION: ClassVar[str] = "2.0"
    # Delivery class: perception (latest wins, may drop), command (reliable,
    # express, real-time priority), state (express, latest wins).
    QOS: ClassVar[QoS] = "perception"
    _SPECS: ClassVar[tuple[tuple[str, ArraySpec], ...]] = ()
    _SPECS_NAMES: ClassVar[tuple[str, ...]] = ()
    _DIMS: ClassVar[tuple[tuple[str, int, str], ...]] = ()

    header: Header = Field(default_factory=Header)

    @classmethod
    def __pydantic_init_subclass__(cls, **kwargs: Any) -> None:
        super().__pydantic_init_subclass__(**kwargs)
        specs = []
        for name, info in cls.model_fields.items():
            specs.extend((name, meta) for meta in info.metadata if isinstance(meta, ArraySpec))
        cls._SPECS = tuple(specs)
        cls._SPECS_NAMES = tuple(name for name, _ in specs)
        cls._DIMS = tuple(
            (name, axis, dim)
            for name, spec in specs
            for axis, dim in enumerate(spec.shape)
            if isinstance(dim, str)
        )

    @model_validator(mode="before")
    @classmethod
    def _check_arrays(cls, data: Any, info: ValidationInfo) -> Any:
        """Every array field against its spec, then the shared dimensions.

        From the wire the arrays come as one :class:`ArrayBlock` whose
        layout (dtypes, shapes, shared dimensions) is checked once per
        distinct layout and whose floats were checked for finiteness as one
        run per dtype by the codec; built in code, each array is checked.
        """
        if not isinstance(data, dict):
            return data
        wire = bool(info.context and info.context.get("wire"))
        data = dict(data)
        if wire:
            block = data.pop(ARRAYS_KEY, None)
            if block is None:
                absent = cls._SPECS_NAMES
            elif isinstance(block, ArrayBlock):
                data.update(block.arrays)
                problem, absent = _layout_check(cls, block.layout)
                if problem:
                    raise ValueError(problem)
                if not block.finite:
                    raise ValueError(_non_finite_field(cls, block.arrays))
            else:
                raise ValueError(f"{ARRAYS_KEY} is a {type(block).__name__}, not an array block")
            for name in absent:  # array fields sent as something else
                if name in data:
                    raise ValueError(f"{name}: expected an array, got {type(data[name]).__name__}")
            return data
        for name, spec in cls._SPECS:
            if name in data:
                try:
                    data[name] = spec.check(data[name], wire)
                except ValueError as exc:
                    raise ValueError(f"{name}: {exc}") from None
        problem = _shared_dimension_problem(cls, {name: data[name].shape for name, _ in cls._SPECS
                                                  if type(data.get(name)) is np.ndarray})
        if problem:
            raise ValueError(problem)
        return data

    def dim(self, name: str) -> int:
        """Size of a shared dimension ('P', 'V', ...), from the first field that has it."""
        for field, axis, dim in self._DIMS:
            if dim == name:
                return getattr(self, field).shape[axis]
        raise KeyError(f"{type(self).__name__} has no dimension {name!r}")


def _shared_dimension_problem(cls: type[Message], shapes: dict[str, tuple[int, ...]]) -> str | None:
    """What is wrong with the shared dimensions of these array shapes, or None."""
    bound: dict[str, tuple[int, str]] = {}
    for name, axis, dim in cls._DIMS:
        shape = shapes.get(name)
        if shape is None:
            continue  # missing: pydantic reports it
        size = shape[axis]
        first = bound.setdefault(dim, (size, name))
        if first[0] != size:
            return f"{name} has {dim}={size} on axis {axis} but {first[1]} has {dim}={first[0]}"
    return None


@functools.lru_cache(maxsize=1024)
def _layout_check(cls: type[Message], layout: Layout) -> tuple[str | None, tuple[str, ...]]:
    """What is wrong with a wire layout for this message class (or None),
    and the class's array fields the layout lacks.

    A function of (class, layout) only, so it is memoised: steady traffic
    (the same people and views frame after frame) pays for it once.
    """
    shapes: dict[str, tuple[int, ...]] = {}
    index = {name: i for i, name in enumerate(layout.names)}
    absent = tuple(name for name, _ in cls._SPECS if name not in index)
    for name, spec in cls._SPECS:
        i = index.get(name)
        if i is None:
            continue  # missing: pydantic reports it
        dtype, shape = layout.dtypes[i], layout.shapes[i]
        if dtype != spec.dtype:
            return f"{name}: dtype {dtype}, expected {spec.dtype}", absent
        if len(shape) != len(spec.shape) or spec.fixed_of(shape) != spec.fixed_sizes:
            return f"{name}: shape {shape}, expected {spec.describe_shape()}", absent
        shapes[name] = shape
    return _shared_dimension_problem(cls, shapes), absent


def _non_finite_field(cls: type[Message], arrays: dict[str, np.ndarray]) -> str:
    """The error naming the first float field with a NaN or infinity."""
    for name, spec in cls._SPECS:
        value = arrays.get(name)
        if spec.is_float and value is not None and not np.isfinite(value).all():
            return f"{name}: contains NaN or infinity"
    return "an array outside this schema contains NaN or infinity"


def _check_index(values: np.ndarray, sizes: tuple[int, ...], what: str, into: tuple[str, ...]) -> None:
    """Column ``j`` of the int32 ``values (n, len(sizes))`` must index 0..sizes[j]-1.

    Read as uint32 a negative index is >= 2**31, so the maximum of each
    column finds both kinds of bad index. The columns are strided slices of
    the values' bytes cast to uint32, and ``max`` runs over those: no numpy
    reduction, whose set-up dominates for a few dozen values.
    """
    if not values.size:
        return
    k = len(sizes)
    flat = memoryview(values.tobytes()).cast("I")  # row-major: column j is flat[j::k]
    for j, (size, name) in enumerate(zip(sizes, into)):
        if max(flat[j::k]) >= size:
            column = values[:, j]
            raise ValueError(f"{what}[:, {j}] must index {name} (0..{size - 1}), "
                             f"got values in [{column.min()}, {column.max()}]")


class NodeDetections(Message):
    """One frame of one ISN: every person and robot its cameras and LiDAR saw.

    Columnar: per-person fields have a leading P axis, per-view fields a
    leading V axis; ``view_index[v] = (person, camera)`` says whose view ``v``
    is and which camera took it. ``view_keypoints`` rows are COCO-style
    ``(u, v, score)`` in undistorted pixels; ``pose`` rows are the planar
    ``[x, y, yaw]`` with covariance ``pose_cov``. The raw per-joint Gaussians of each view
    (back-projection, paper eqs. 1-6) travel so the central layer can run
    the multi-view MLE (eq. 7) itself.
    """

    SCHEMA: ClassVar[str] = "sapcope.NodeDetections"

    node_id: str
    cameras: list[str]
    camera_capture_ns: Array("<i8", ("C",))

    view_index: Array("<i4", ("V", 2))
    view_keypoints: Array("<f4", ("V", J, 3))
    view_bbox_px: Array("<f4", ("V", 4))
    view_mean: Array("<f8", ("V", J, 3))
    view_cov: Array("<f8", ("V", J, 3, 3))
    view_valid: Array("|b1", ("V", J))

    lidar_mean: Array("<f8", ("P", J, 3))
    lidar_cov: Array("<f8", ("P", J, 3, 3))
    lidar_valid: Array("|b1", ("P", J))

    joints: Array("<f8", ("P", J, 3))
    joints_valid: Array("|b1", ("P", J))
    stature_m: Array("<f8", ("P",))
    score: Array("<f8", ("P",))
    pose: Array("<f8", ("P", 3))
    pose_cov: Array("<f8", ("P", 3, 3))

    robot_pose: Array("<f8", ("R", 3))
    robot_pose_cov: Array("<f8", ("R", 3, 3))

    timings_ms: dict[str, float] = Field(default_factory=dict)
    health: dict[str, str] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _indices(self) -> "NodeDetections":
        n_cameras = len(self.cameras)
        if self.camera_capture_ns.shape[0] != n_cameras:
            raise ValueError(
                f"camera_capture_ns has {self.camera_capture_ns.shape[0]} entries for {n_cameras} cameras"
            )
        _check_index(self.view_index, (self.joints.shape[0], n_cameras), "view_index", ("persons", "cameras"))
        return self

    @property
    def n_persons(self) -> int:
        return int(self.joints.shape[0])


class Tracks(Message):
    """The central layer's tracks, extrapolated to ``stamp_ns``.

    ``state`` rows are the CVTR state ``[x, y, yaw, v, omega]``.
    """

    SCHEMA: ClassVar[str] = "sapcope.Tracks"
    PERSON: ClassVar[int] = 0
    ROBOT: ClassVar[int] = 1

    stamp_ns: int = Stamp
    track_id: Array("<i8", ("K",))
    track_class: Array("<u1", ("K",))
    state: Array("<f8", ("K", 5))
    cov: Array("<f8", ("K", 5, 5))
    confirmed: Array("|b1", ("K",))
    last_update_ns: Array("<i8", ("K",))
    mode: Literal["delay_aware", "baseline"] = "delay_aware"


class PlanCommand(Message):
    """One MPC plan for one robot: apply ``u0`` now, the rest is the plan.

    Inputs are ``[v_f, v_r, d_f, d_r]`` (m/s, m/s, rad, rad); ``x_pred`` rows
    are ``[X, Y, psi]``. ``header.capture_ns`` is the capture stamp of the
    oldest perception data the plan used (for capture-to-command latency).
    """

    SCHEMA: ClassVar[str] = "sapcope.PlanCommand"
    QOS: ClassVar[QoS] = "command"

    robot_id: str
    u0: Array("<f8", (4,))
    u_seq: Array("<f8", ("N", 4))
    x_pred: Array("<f8", ("M", 3))
    plan_ns: int = Stamp
    valid_until_ns: int = Stamp
    status: str = "solved"
    solve_ms: float = Field(0.0, ge=0)

    @model_validator(mode="after")
    def _valid_until(self) -> "PlanCommand":
        if self.valid_until_ns < self.plan_ns:
            raise ValueError(f"valid_until_ns {self.valid_until_ns} is before plan_ns {self.plan_ns}")
        return self


RobotMode = Literal["idle", "running", "stopping", "estop"]


class RobotState(Message):
    """The bed as its bridge sees it."""

    SCHEMA: ClassVar[str] = "sapcope.RobotState"
    QOS: ClassVar[QoS] = "state"

    robot_id: str
    stamp_ns: int = Stamp
    pose: Array("<f8", (3,))
    velocity: Array("<f8", (3,))
    wheel_speed: Array("<f8", (2,))
    steering: Array("<f8", (2,))
    commanded: Array("<f8", (4,))
    mode: RobotMode = "idle"
    faults: list[str] = Field(default_factory=list)
    last_cmd_seq: int = Count
    last_cmd_capture_ns: int = Count


class WorldTruth(Message):
    """The simulator's ground truth at ``stamp_ns`` (sim and benchmarks only)."""

    SCHEMA: ClassVar[str] = "sapcope.WorldTruth"

    stamp_ns: int = Stamp
    person_id: Array("<i8", ("P",))
    joints: Array("<f8", ("P", J, 3))
    position: Array("<f8", ("P", 2))
    yaw: Array("<f8", ("P",))
    velocity: Array("<f8", ("P", 2))
    stature_m: Array("<f8", ("P",))
    robot_pose: Array("<f8", (3,))
    robot_size: Array("<f8", (2,))
    done: bool = False


class Health(Message):
    """A process's periodic health report."""

    SCHEMA: ClassVar[str] = "sapcope.Health"

    process: str
    status: Literal["ok", "degraded", "failed"] = "ok"
    counters: dict[str, int] = Field(default_factory=dict)
    rejected: dict[str, int] = Field(default_factory=dict)
    detail: dict[str, str] = Field(default_factory=dict)


MESSAGE_TYPES: tuple[type[Message], ...] = (NodeDetections, Tracks, PlanCommand, RobotState, WorldTruth, Health)
