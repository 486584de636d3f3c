"""Which PlanCommands the bridge obeys.

Pure core: the caller passes the command's header/body fields and the receive
time (float seconds, same clock as the stamps). A command is accepted only if

- its header source is one of the allowed sources (the central layer),
- it is addressed to this robot,
- it is not stale: `now - plan_t <= max_age` and `plan_t <= now + max_skew`,
- it has not expired: `now <= valid_until_t`,
- it is not a replay: its plan stamp is newer than the last accepted plan of
  that source (`plan_t > last_plan_t`); the same `seq` again is a duplicate.

Order is decided by the plan stamp, not by the sequence number: a `seq` is a
counter any publisher can set, and one forged command with a huge `seq` must
not lock the real central layer out (it did, while "newer" meant a higher
`seq`). A source that restarts (the central layer was killed and started
again) begins again at a low `seq`; its plans are newer, so it is obeyed at
once (`restarted` flags the regression). A replayed command is rejected: its
plan stamp is not newer than the last accepted one, or it is stale or expired.

Who may command is not decided here: the bridge verifies each command's
signature (`schemas.signing`) before the gate sees it; `source` is only the
payload's claim and checked as such.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# Stable reason keys, used as counter names in RobotState/Health.
ACCEPTED = "accepted"
UNAUTHORISED = "unauthorised_source"
WRONG_ROBOT = "wrong_robot"
STALE = "stale"
FUTURE = "future_stamp"
EXPIRED = "expired"
DUPLICATE = "duplicate_seq"
REPLAYED = "replayed"  # plan stamp not newer than the last accepted plan
MALFORMED = "malformed"  # counted by the node for payloads the gate never sees
REASONS = (UNAUTHORISED, WRONG_ROBOT, STALE, FUTURE, EXPIRED, DUPLICATE, REPLAYED, MALFORMED)


@dataclass(frozen=True)
class GateDecision:
    accepted: bool
    reason: str  # ACCEPTED or one of REASONS
    restarted: bool = False  # accepted as the first command of a restarted source


@dataclass
class _SourceState:
    last_seq: int
    last_plan_t: float
    last_accept_t: float


@dataclass
class CommandGate:
    """Stateful filter of incoming commands (one per bridge)."""

    robot_id: str
    allowed_sources: frozenset[str]
    max_age_s: float
    max_skew_s: float
    _sources: dict[str, _SourceState] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.allowed_sources = frozenset(self.allowed_sources)
        if not self.allowed_sources:
            raise ValueError("allowed_sources must name at least one source (the central layer)")
        for name in ("max_age_s", "max_skew_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    @classmethod
    def from_config(cls, bridge) -> "CommandGate":
        """From a `BridgeConfig`."""
        return cls(
            robot_id=bridge.robot_id,
            allowed_sources=frozenset(bridge.allowed_sources),
            max_age_s=bridge.max_command_age_s,
            max_skew_s=bridge.max_clock_skew_s,
        )

    def check(
        self,
        *,
        source: str,
        robot_id: str,
        seq: int,
        plan_t: float,
        valid_until_t: float,
        now: float,
    ) -> GateDecision:
        """Decide on one command; accepted commands update the per-source sequence state."""
        if source not in self.allowed_sources:
            return GateDecision(False, UNAUTHORISED)
        if robot_id != self.robot_id:
            return GateDecision(False, WRONG_ROBOT)
        if plan_t > now + self.max_skew_s:
            return GateDecision(False, FUTURE)
        if now - plan_t > self.max_age_s:
            return GateDecision(False, STALE)
        if now > valid_until_t:
            return GateDecision(False, EXPIRED)
        state = self._sources.get(source)
        restarted = False
        if state is not None:
            if seq == state.last_seq:
                return GateDecision(False, DUPLICATE)
            if not plan_t > state.last_plan_t:
                return GateDecision(False, REPLAYED)
            restarted = seq < state.last_seq
        self._sources[source] = _SourceState(int(seq), float(plan_t), float(now))
        return GateDecision(True, ACCEPTED, restarted)
