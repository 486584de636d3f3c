"""The bridge's speed-and-separation monitor (safety layer 3 of DESIGN.md section 7).

Pure core: numpy in, dataclass out, time is an argument (int64 ns), no I/O.
It uses the central layer's `Tracks` directly and nothing of the planner, so a
planner bug can not drive the bed into someone.

Geometry, per tracked person j (PERSON class only, confirmed or not), with the
person's CVTR row ``[x, y, yaw, v, omega]`` extrapolated at constant velocity
from the tracks' stamp to now:

    p_j  = [x, y] + v [cos yaw, sin yaw] (t_now - t_stamp)
    r_j  = r + min(n_sigma sqrt(lambda_max(P_xy,j)), max_uncertainty)   disc radius, with the
                                                        track's position uncertainty when given
    d_j  = dist(robot rectangle, p_j) - r_j             border-to-border gap [m]
    n_j  = (p_j - q_j) / |p_j - q_j|                    q_j: closest rectangle border point
    c_j  = max(0, -v_p,j . n_j)                         the person's closing speed [m/s]
    k_j  = min(max(0, (v + omega x (q_j - P)) . n_j) / |v|, K_MAX)

k_j is the speed at which the bed's border point q_j approaches the person per
unit of CG speed (v the bed's CG velocity, omega its yaw rate, P its CG;
scaling both wheel speeds by one factor scales v and omega alike, and
|v| <= max(|v_f|, |v_r|), so per unit of wheel speed this is conservative);
without a yaw rate k_j = max(0, e . n_j), e = v / |v|. While the bed stands (|v| below
STANDSTILL_MPS) its commanded direction of travel e is used, and with none
known k_j = 1 (any direction).

Stopping condition: over the reaction time T_r the bed keeps its speed v, then
brakes at a; in that time the person keeps closing at c_j. The gap left when
the bed stands must be at least the margin m:

    d_j - m  >=  k_j (v T_r + v^2 / (2 a))  +  c_j (T_r + v / a)

i.e. with D_j = d_j - m - c_j T_r, A_j = k_j / (2 a), B_j = k_j T_r + c_j / a:

    A_j v^2 + B_j v - D_j <= 0   =>   v <= v_j = 2 D_j / (B_j + sqrt(B_j^2 + 4 A_j D_j))

(the cancellation-free root). A_j = B_j = 0 (neither the bed nor the person
closes, however near they are) gives no cap; otherwise D_j <= 0 gives v_j = 0.
The cap is min_j v_j. A person who walks into a bed that stands is not the
bed's contact; one behind the bed walking away (k_j = c_j = 0) does not cap.

Track age a_t = max(t_now - t_stamp, t_now - t_received, t_now - t_capture - L)
(the arrival time guards against stamps from a clock that runs ahead; the
capture stamp of the data the tracks rest on, less the allowed perception
latency L = data_latency_s, against a central layer that keeps publishing
tracks no sensor backs any more): a_t > stale_after: cap <= creep ("stale");
a_t > dead_after or no tracks ever: cap = 0 ("dead").

The bed's wheel speeds bound its CG speed (the CG lies between the wheels on a
rigid body: |v_CG| <= max(|v_f|, |v_r|)), so the cap is applied to the wheel
speeds, both scaled by one factor (steering, hence the path's curvature, kept).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np

from schemas.config.separation import SeparationConfig
from schemas.geometry import rect_point_closest

PERSON = 0  # Tracks.PERSON
STANDSTILL_MPS = 0.02  # below this measured CG speed the direction of travel is unknown
K_MAX = 3.0  # bound of k_j, which grows without bound as the bed turns on the spot (|v| -> 0)
NS = 1e-9
ZERO_LENGTH = 1e-9  # a distance (m) or direction norm below this counts as zero: no direction from it

REASONS = ("clear", "near", "stale", "dead", "disabled")


@dataclass(frozen=True)
class SeparationCap:
    """The monitor's verdict for one control tick."""

    speed_mps: float  # largest |wheel speed| allowed now (math.inf = no limit)
    reason: str  # one of REASONS: "clear" | "near" | "stale" | "dead" | "disabled"
    nearest_m: float  # border-to-border distance robot rectangle -> nearest person disc (inf if none)
    closing_mps: float  # that person's closing speed towards the robot (>= 0)


class SeparationMonitor:
    """Caps the bed's wheel speed from the tracked people's distance and closing speed."""

    def __init__(self, cfg: SeparationConfig, robot_length_m: float, robot_width_m: float) -> None:
        if not (robot_length_m > 0 and robot_width_m > 0):
            raise ValueError(f"robot footprint must be positive, got {robot_length_m} x {robot_width_m} m")
        self.cfg = cfg
        self.length = float(robot_length_m)
        self.width = float(robot_width_m)
        self.interventions: dict[str, int] = collections.Counter()
        self._stamp_ns: int | None = None
        self._received_ns: int | None = None
        self._capture_ns: int | None = None
        self._pos = np.zeros((0, 2))  # (P, 2) person positions at the stamp
        self._vel = np.zeros((0, 2))  # (P, 2) person velocities (world)
        self._radius = np.zeros(0)  # (P,) disc radii (person + position uncertainty)

    # -- inputs ---------------------------------------------------------------------
    def update_tracks(self, stamp_ns: int, state: np.ndarray, track_class: np.ndarray,
                      confirmed: np.ndarray, cov: np.ndarray | None = None,
                      received_ns: int | None = None, capture_ns: int | None = None) -> None:
        """state (K, 5) CVTR rows [x, y, yaw, v, omega] valid at stamp_ns (Tracks message fields);
        only PERSON tracks (class 0) count; unconfirmed tracks count too (safety).
        cov (K, 5, 5) optional: the tracks' covariances; their position block widens the discs.
        received_ns optional: when the message arrived (same clock as cap's now_ns).
        capture_ns optional: capture stamp of the data the tracks rest on (Tracks.header.capture_ns;
        0 = none ever)."""
        st = np.asarray(state, dtype=float).reshape(-1, 5) if np.size(state) else np.zeros((0, 5))
        cls = np.asarray(track_class).reshape(-1)
        conf = np.asarray(confirmed).reshape(-1)
        if not (len(cls) == len(conf) == len(st)):
            raise ValueError(
                f"tracks: state {st.shape}, track_class {cls.shape} and confirmed {conf.shape} must have K rows each"
            )
        if not np.all(np.isfinite(st)):
            raise ValueError("tracks: state must be finite")
        extra = np.zeros(len(st))
        if cov is not None:
            c = np.asarray(cov, dtype=float)
            if c.shape != (len(st), 5, 5) or not np.all(np.isfinite(c)):
                raise ValueError(f"tracks: cov must be finite with shape ({len(st)}, 5, 5), got {c.shape}")
            # largest eigenvalue of the symmetric 2x2 position block: m + sqrt(((a - b)/2)^2 + o^2)
            a, b, o = c[:, 0, 0], c[:, 1, 1], 0.5 * (c[:, 0, 1] + c[:, 1, 0])
            lam = 0.5 * (a + b) + np.sqrt((0.5 * (a - b)) ** 2 + o**2)
            extra = np.minimum(self.cfg.uncertainty_sigmas * np.sqrt(np.maximum(lam, 0.0)),
                               self.cfg.max_uncertainty_m)
        if self._stamp_ns is not None and int(stamp_ns) < self._stamp_ns:
            return  # an older message arriving late never replaces newer tracks
        is_person = cls == PERSON
        people = st[is_person]
        self._stamp_ns = int(stamp_ns)
        self._received_ns = int(stamp_ns) if received_ns is None else int(received_ns)
        self._capture_ns = None if capture_ns is None else int(capture_ns)
        self._pos = people[:, 0:2].copy()
        self._vel = people[:, 3:4] * np.stack([np.cos(people[:, 2]), np.sin(people[:, 2])], 1)
        self._radius = self.cfg.person_radius_m + extra[is_person]

    # -- verdict --------------------------------------------------------------------
    def cap(self, robot_pose: np.ndarray, robot_velocity: np.ndarray, now_ns: int,
            travel_dir: np.ndarray | None = None) -> SeparationCap:
        """robot_pose (3,) [X, Y, psi]; robot_velocity (2,) world-frame CG velocity [m/s]
        or (3,) [vx, vy, psi_dot] (the yaw rate then counts for the border points). People
        are extrapolated from stamp_ns to now_ns (constant velocity); the cap is the largest speed from which braking at
        decel after reaction_time keeps margin_m to every person (module docstring).
        travel_dir (2,): world direction the bed is commanded to move, used while it
        stands (measured speed < STANDSTILL_MPS); without it any direction is assumed."""
        cfg = self.cfg
        if not cfg.enabled:
            return SeparationCap(math.inf, "disabled", math.inf, 0.0)
        if self._stamp_ns is None:
            return SeparationCap(0.0, "dead", math.inf, 0.0)
        age_s, fresh_s = self._ages(now_ns)
        if fresh_s > cfg.dead_after_s:
            return SeparationCap(0.0, "dead", math.inf, 0.0)
        pose = np.asarray(robot_pose, dtype=float)[:3]
        vel_in = np.asarray(robot_velocity, dtype=float).reshape(-1)
        vel = vel_in[:2]
        omega = float(vel_in[2]) if len(vel_in) >= 3 else 0.0
        if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(vel_in))):
            return SeparationCap(0.0, "dead", math.inf, 0.0)  # no trustworthy own state: stand
        speed, nearest, closing = math.inf, math.inf, 0.0
        if len(self._pos):
            speed, nearest, closing = self._people_cap(pose, vel, omega, age_s, travel_dir)
        if fresh_s > cfg.stale_after_s:
            return SeparationCap(min(speed, cfg.creep_mps), "stale", nearest, closing)
        return SeparationCap(speed, "clear" if math.isinf(speed) else "near", nearest, closing)

    def _ages(self, now_ns: int) -> tuple[float, float]:
        """(extrapolation span of the people, staleness of the data) at now_ns, both s."""
        age_s = (int(now_ns) - self._stamp_ns) * NS  # extrapolation span of the people
        fresh_s = max(age_s, (int(now_ns) - self._received_ns) * NS)  # staleness
        if self._capture_ns is not None:
            fresh_s = max(fresh_s, (int(now_ns) - self._capture_ns) * NS - self.cfg.data_latency_s)
        return age_s, fresh_s

    def _people_cap(self, pose: np.ndarray, vel: np.ndarray, omega: float, age_s: float,
                    travel_dir: np.ndarray | None) -> tuple[float, float, float]:
        """(cap speed over the people, nearest gap d_j, that person's closing speed c_j) (module docstring)."""
        cfg = self.cfg
        # p_j = p_j(stamp) + v_j (t_now - t_stamp)   (P, 2)
        p = self._pos + self._vel * max(age_s, 0.0)
        q, dist = rect_point_closest(pose, self.length, self.width, p)
        gap = dist - self._radius  # d_j (P,)
        rel = p - q
        norm = np.linalg.norm(rel, axis=1)
        # n_j points from the bed to the person; inside the rectangle: from the CG
        inside = norm < ZERO_LENGTH
        rel = np.where(inside[:, None], p - pose[:2], rel)
        norm = np.maximum(np.linalg.norm(rel, axis=1), ZERO_LENGTH)
        n = rel / norm[:, None]
        c = np.maximum(0.0, -np.einsum("pi,pi->p", self._vel, n))  # c_j (P,)
        k = _approach_factor(n, q, pose, vel, omega, travel_dir)
        t_r, a = cfg.reaction_time_s, cfg.decel_mps2
        # D_j = d_j - m - c_j T_r, A_j = k_j/(2a), B_j = k_j T_r + c_j/a
        big_d = gap - cfg.margin_m - c * t_r
        big_a = k / (2.0 * a)
        big_b = k * t_r + c / a
        # v_j = 2 D_j / (B_j + sqrt(B_j^2 + 4 A_j D_j)); A_j = B_j = 0 -> inf; else D_j <= 0 -> 0
        den = big_b + np.sqrt(big_b**2 + 4.0 * big_a * np.maximum(big_d, 0.0))
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # B_j tiny: v_j -> inf
            v_j = np.where(big_b <= 0.0, np.inf, np.where(big_d <= 0.0, 0.0, 2.0 * big_d / den))
        j = int(np.argmin(v_j))
        i_near = int(np.argmin(gap))
        return float(v_j[j]), float(gap[i_near]), float(c[i_near])

    # -- apply ----------------------------------------------------------------------
    def limit(self, u: np.ndarray, cap: SeparationCap) -> np.ndarray:
        """u (4,) [v_f, v_r, d_f, d_r] -> u with both wheel speeds scaled by one factor so that
        max(|v_f|, |v_r|) <= cap.speed_mps (steering untouched, direction kept).

            s = min(1, cap / max(|v_f|, |v_r|)),   [v_f, v_r] <- s [v_f, v_r]
        """
        out = np.array(u, dtype=float, copy=True)
        if out.shape != (4,) or not np.all(np.isfinite(out)):
            raise ValueError(f"u must be 4 finite numbers [v_f, v_r, d_f, d_r], got {u!r}")
        peak = float(np.max(np.abs(out[:2])))
        if peak > cap.speed_mps + 1e-12:
            scale = max(cap.speed_mps, 0.0) / peak
            out[:2] *= scale
            self.interventions[cap.reason] += 1
        return out


def _approach_factor(n: np.ndarray, q: np.ndarray, pose: np.ndarray, vel: np.ndarray, omega: float,
                     travel_dir: np.ndarray | None) -> np.ndarray:
    """k_j (P,): how fast the bed's nearest border point q_j (P, 2) approaches person j along n_j (P, 2),
    per unit of bed speed. Moving: the border point's velocity v + omega x (q - P), capped at K_MAX;
    standing (speed < STANDSTILL_MPS): along the commanded travel direction, or 1 (any direction)."""
    v_norm = float(np.hypot(vel[0], vel[1]))
    if v_norm >= STANDSTILL_MPS:
        # border point velocity v + omega x (q - P), per unit of bed speed   (P, 2)
        arm = q - pose[:2]
        v_q = (vel[None, :] + omega * np.stack([-arm[:, 1], arm[:, 0]], 1)) / v_norm
        return np.minimum(np.maximum(0.0, np.einsum("pi,pi->p", v_q, n)), K_MAX)  # k_j (P,)
    e = None
    if travel_dir is not None:
        td = np.asarray(travel_dir, dtype=float)[:2]
        td_norm = float(np.hypot(td[0], td[1]))
        if np.isfinite(td_norm) and td_norm > ZERO_LENGTH:
            e = td / td_norm
    return np.ones(len(n)) if e is None else np.maximum(0.0, n @ e)
