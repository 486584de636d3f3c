"""What a received message may mean (the `[plausibility]` section).

The codec checks types, shapes and finiteness; these bounds are what the
receivers (central layer, world) check on top before they believe a message
(`central_layer.plausibility`). All times in seconds, distances in metres.
"""

from __future__ import annotations

from pydantic import Field

from schemas.config.base import Section


class PlausibilityConfig(Section):
    """Bounds on the content of NodeDetections and RobotState."""

    stamp_ahead_s: float | None = Field(
        None,
        gt=0,
        le=10.0,
        description="A capture stamp further ahead of the receiver's clock than this is rejected (future_stamp). "
        "Unset: tracker.clock_max_offset_s + 0.2 s (the largest clock offset the tracker corrects, plus jitter).",
    )
    map_margin_m: float = Field(
        0.5, ge=0, le=10.0,
        description="A person farther than this outside the hallway is dropped from its frame (a false detection "
        "behind a wall, a reflection); the rest of the frame is used.",
    )
    map_reject_m: float = Field(
        5.0, gt=0, le=1000.0,
        description="A message with any position (person, joint, Gaussian mean, robot) farther than this outside "
        "the hallway is rejected whole (outside_map): no camera of the site sees there.",
    )
    person_speed_max_mps: float = Field(
        3.0, gt=0, le=15.0,
        description="Speed no person exceeds (a brisk run in a ward); a node's person that moved faster since its "
        "previous frame is dropped from the frame (too_fast).",
    )
    position_noise_m: float = Field(
        0.5, ge=0, le=5.0,
        description="Allowance for detection noise and track swaps in the speed check: a person must move farther "
        "than person_speed_max_mps * dt + this to count as too fast.",
    )
    same_person_m: float = Field(
        1.5, gt=0, le=10.0,
        description="A person of a frame is compared with the nearest person of the node's previous frame only within "
        "this distance (farther: somebody else, e.g. a person entering the view).",
    )
    robot_jump_m: float = Field(
        0.3, ge=0, le=10.0,
        description="A RobotState whose position is farther than robot.v_max * dt + this from the last believed one "
        "is rejected (robot_jump).",
    )
    robot_resync_s: float = Field(
        2.0, gt=0, le=60.0,
        description="After this long without a believed RobotState (the bridge restarted, the bed was moved by hand) "
        "the next plausible one is believed wherever it is.",
    )
    log_every_s: float = Field(5.0, gt=0, description="Rejections are logged at most once per this interval, per receiver.")
