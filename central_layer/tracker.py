"""Delay-aware multi-target tracker of people and the robot (pure core).

Pipeline for every instant of data (a *group*: frames of different nodes
whose corrected capture stamps lie within `fusion_window_s`):

    cross-node association + multi-view fusion (fusion.fuse_frames)
    -> predict every track to the group's capture time (people: IMM of three
       EKFs, steady CVTR, manoeuvre CVTR and stopping (speed and turn rate
       decaying, the damped model of `ekf.py`); robot: steady and manoeuvre; `imm.py` /
       `ekf.py`, run as compiled kernels on all tracks of a class at once,
       `tracking_kernel.py`)
    -> gated Hungarian assignment tracks <-> measurements (per class: people, robot)
    -> EKF update (yaw only when its innovation passes the flip gate)
    -> births (tentative; none inside the gate of an existing track),
       confirmation after `confirm_hits`, deletion after
       `tentative_timeout_s` / `coast_timeout_s` without updates (short
       occlusions keep their identity; tracks older than `output_coast_s`
       are kept for re-association but not published).

Delay compensation (the whole method: `delay_compensation`): each frame is
applied at its own capture time, corrected for its node's clock offset
(`clock.ClockOffsets`). Frames arrive in any order: the tracker keeps the
frames and a snapshot of the track set before each processed group for
`history_s` (`delay_compensation.CaptureHistory`); a frame older than data
already used rolls the track set back to the snapshot before the first
affected group and re-filters every later group in capture order, so the
result equals the one of in-order arrival. Outputs are extrapolated to the query time
(`tracks_at(t)`) by the IMM prediction: the model-probability-weighted mix of
the CVTR and the stopping extrapolations, so a person the data show slowing
down is not carried on at walking speed through the delay and publish horizon.

Time is an argument (float seconds, CL clock) everywhere; nothing here reads a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from central_layer import ekf, imm
from central_layer import tracking_kernel as _tk
from central_layer.tracking_kernel import wrap_angle as _wrap
from central_layer.association import associate_tracks, mahalanobis_cost
from central_layer.clock import ClockOffsets
from central_layer.delay_compensation import CaptureHistory, Entry
from central_layer.frames import PERSON, ROBOT, Detections, NodeFrame
from central_layer.fusion import FusionParams, fuse_frames
from schemas.config.tracking import TrackerConfig


# Yaw variance that makes a [x, y, yaw] update a position-only one (rad^2).
_NO_YAW_VAR = 1.0e8
# People's third IMM model, "stopping": speed and turn rate decay with this time
# constant (s; the damped model of ekf.py), process noise of the steady model. A stop of a
# 1.2 m/s walker at 1.5 m/s^2 takes 0.8 s; the model predicts most of the
# remaining distance, v tau, within a few tau.
STOP_TAU_S = 0.2
# Switching rates (1/s) into the stopping model (from steady and from manoeuvre)
# and out of it (split evenly: restart steadily / as a manoeuvre). Measured on
# `bench delay`: larger rates into it drag steady walkers' extrapolations back.
STOP_RATES_HZ = (0.05, 1.0)
# Slack of the output's age comparisons (s): absorbs float rounding of stamp differences only.
_TIME_EPS_S = 1e-9
# Yaw gate rejections in a row after which the track's heading, not the detections, is taken to be wrong.
_YAW_REJECTS_TO_REVISE = 4
# A rejected yaw innovation within this of pi is a front/back flip (rad).
_FLIP_TOL_RAD = np.pi / 4
# Heading variance a wrong heading is opened to when it is not a flip (rad^2): (90 deg)^2.
_OPENED_YAW_VAR = (np.pi / 2) ** 2
# Heading variance of a track born without a usable yaw (rad^2): any heading.
_UNKNOWN_YAW_VAR = np.pi**2
# A track moving backwards faster than this (m/s) and by more than this many sds of its speed
# has its heading reversed (canonical heading: people walk forwards).
_BACKWARD_MIN_SPEED_MPS = 0.2
_BACKWARD_SIGMAS = 2.0


def _scatter(trs: list, xs: np.ndarray, Ps: np.ndarray, mu: np.ndarray, x: np.ndarray, P: np.ndarray) -> None:
    """Give track k of `trs` (K) row k of a batch: xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M), x (K, 5), P (K, 5, 5).

    x, P become views into the batch; the model arrays stay in it (`Track.models`, row k). No copies:
    nothing writes a track's arrays in place, see Track.copy."""
    models = (xs, Ps, mu)
    for k, (tr, x_k, P_k) in enumerate(zip(trs, x, P)):
        tr.models, tr.row, tr.x, tr.P = models, k, x_k, P_k


def _stack_models(trs: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The model arrays of tracks `trs` (K, all with M models) as a batch xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M).

    When the tracks are, in order, all the rows of one batch (the usual step: as the previous
    prediction or update left them, `_scatter`), that batch itself (the kernels only read it);
    else the tracks' rows stacked."""
    models = trs[0].models
    if models[2].shape[0] == len(trs) and all(tr.models is models and tr.row == k for k, tr in enumerate(trs)):
        return models
    return np.array([tr.xs for tr in trs]), np.array([tr.Ps for tr in trs]), np.array([tr.mu for tr in trs])


def _yaw_gates(x: np.ndarray, P: np.ndarray, rows: np.ndarray, det: Detections, cols: np.ndarray,
               gate_chi2: float) -> zip:
    """The yaw gate (`tracking_kernel.yaw_gate`) of the pairs (track rows[n] of the predicted states
    x (K, 5), P (K, 5, 5), detection cols[n] of det): per pair (outcome, innovation) as Python scalars."""
    nu, state = np.empty(rows.shape[0]), np.empty(rows.shape[0], np.int64)
    _tk.yaw_gate(x, P, rows, np.ascontiguousarray(det.yaw, float), np.ascontiguousarray(det.yaw_var, float),
                 np.ascontiguousarray(det.yaw_valid, bool), cols, float(gate_chi2), nu, state)
    return zip(state.tolist(), nu.tolist())


def _sqrt(p: float) -> float:
    """sqrt of a scalar as np.sqrt does it (nan for p < 0 or nan), without numpy's call overhead."""
    return math.sqrt(p) if p >= 0.0 else math.nan


@dataclass
class Track:
    """One tracked object: an IMM over CVTR (and, for people, stopping) models at the tracker's time.

    xs (M, 5) per-model states [x, y, yaw, v, omega], Ps (M, 5, 5), mu (M,) model probabilities:
    row `row` of the batch `models` = (xs (K, M, 5), Ps (K, M, 5, 5), mu (K, M)) of the kernel call
    that computed them (`_scatter`; a track of its own: K = 1, `set_models`); x (5,), P (5, 5)
    their combination (kept in step).
    """

    track_id: int
    cls: int
    models: tuple[np.ndarray, np.ndarray, np.ndarray]
    row: int = 0
    hits: int = 1
    confirmed: bool = False
    born: float = 0.0
    last_update: float = 0.0
    yaw_rejects: int = 0
    x: np.ndarray = field(default_factory=lambda: np.zeros(5))
    P: np.ndarray = field(default_factory=lambda: np.eye(5))
    # latest detections per node: node -> ((stamp, position (2,), cov (2, 2), prior velocity (vx, vy)), ...) (<= 3)
    recent: dict = field(default_factory=dict)

    @property
    def xs(self) -> np.ndarray:
        return self.models[0][self.row]

    @property
    def Ps(self) -> np.ndarray:
        return self.models[1][self.row]

    @property
    def mu(self) -> np.ndarray:
        return self.models[2][self.row]

    def set_models(self, xs: np.ndarray, Ps: np.ndarray, mu: np.ndarray) -> None:
        """Make xs (M, 5), Ps (M, 5, 5), mu (M,) the track's own model arrays (a batch of one) and
        recombine x, P."""
        self.models, self.row = (xs[None], Ps[None], mu[None]), 0
        x, P = imm.combine_batch(*self.models)
        self.x, self.P = x[0], P[0]

    def copy(self) -> "Track":
        """A copy with its own scalars and `recent`, sharing the arrays (copy-on-write).

        Sharing is safe because no array of a track is ever written in place: the
        filter replaces models, x, P by new arrays (`_flip` and `_yaw_usable`
        copy before they modify). This makes the tracker's per-group snapshot
        (`_State.copy`) a few attribute copies instead of five array copies per track.
        """
        c = object.__new__(Track)
        c.__dict__.update(self.__dict__)
        c.recent = dict(self.recent)
        return c


@dataclass(frozen=True)
class TrackSet:
    """Tracks valid at `stamp` (s). K tracks.

    track_id (K,) int64, track_class (K,) uint8, state (K, 5), cov (K, 5, 5),
    confirmed (K,) bool, last_update (K,) float s (capture time of the last detection used).
    """

    stamp: float
    track_id: np.ndarray
    track_class: np.ndarray
    state: np.ndarray
    cov: np.ndarray
    confirmed: np.ndarray
    last_update: np.ndarray

    @property
    def k(self) -> int:
        return int(self.track_id.shape[0])

    def select(self, mask: np.ndarray) -> "TrackSet":
        return TrackSet(
            self.stamp,
            self.track_id[mask],
            self.track_class[mask],
            self.state[mask],
            self.cov[mask],
            self.confirmed[mask],
            self.last_update[mask],
        )

    @classmethod
    def empty(cls, stamp: float) -> "TrackSet":
        return cls(
            float(stamp),
            np.zeros(0, np.int64),
            np.zeros(0, np.uint8),
            np.zeros((0, 5)),
            np.zeros((0, 5, 5)),
            np.zeros(0, bool),
            np.zeros(0),
        )


def fusion_params(cfg: TrackerConfig, mle=None, **overrides) -> FusionParams:
    """Fusion parameters: gates and noise floors from [tracker], solver settings from [perception.mle] if given."""
    base = dict(
        gate_chi2=cfg.assoc_gate_chi2,
        gate_m=cfg.assoc_gate_m,
        pos_sigma_floor_m=cfg.pos_sigma_floor_m,
        yaw_sigma_floor_rad=cfg.yaw_sigma_floor_rad,
        yaw_sigma_max_rad=cfg.yaw_sigma_max_rad,
    )
    base.update(overrides)
    return FusionParams.from_mle(mle, **base) if mle is not None else FusionParams(**base)


@dataclass
class _State:
    """Everything re-filtering restores: the tracks, the filter time and the id counter."""

    tracks: list[Track] = field(default_factory=list)
    t: float | None = None
    next_id: int = 1

    def copy(self) -> "_State":
        return _State([tr.copy() for tr in self.tracks], self.t, self.next_id)


def process_noises(cfg: TrackerConfig) -> dict[int, list[ekf.ProcessNoise]]:
    """The IMM models' process noises per class. People: steady CVTR, manoeuvre CVTR, stopping
    (the steady noise, speed and turn rate decaying with STOP_TAU_S); robot: steady and
    manoeuvre (the steady sigmas times `robot_maneuver_factor`)."""
    f = cfg.robot_maneuver_factor
    steady = ekf.ProcessNoise(cfg.accel_sigma, cfg.yaw_accel_sigma, cfg.lateral_sigma)
    return {
        PERSON: [
            steady,
            ekf.ProcessNoise(cfg.maneuver_accel_sigma, cfg.maneuver_yaw_accel_sigma, cfg.maneuver_lateral_sigma),
            replace(steady, speed_tau_s=STOP_TAU_S),
        ],
        ROBOT: [
            ekf.ProcessNoise(cfg.robot_accel_sigma, cfg.robot_yaw_accel_sigma, cfg.robot_lateral_sigma),
            ekf.ProcessNoise(
                cfg.robot_accel_sigma * f, cfg.robot_yaw_accel_sigma * f, cfg.robot_lateral_sigma * f
            ),
        ],
    }


def switching_rates(cfg: TrackerConfig) -> dict[int, np.ndarray]:
    """IMM switching rate matrices Lam (1/s, rows sum to 0) per class. People, models [steady, manoeuvre, stopping]:

        [[-a - s_in, a,        s_in ],
         [ b,       -b - s_in, s_in ],
         [ s_out/2,  s_out/2, -s_out]]

    a = maneuver_rate_hz, b = steady_rate_hz, (s_in, s_out) = STOP_RATES_HZ; robot: the 2x2 block of a, b.
    """
    a, b = cfg.maneuver_rate_hz, cfg.steady_rate_hz
    s_in, s_out = STOP_RATES_HZ
    return {
        PERSON: np.array([[-a - s_in, a, s_in], [b, -b - s_in, s_in], [s_out / 2, s_out / 2, -s_out]]),
        ROBOT: np.array([[-a, a], [b, -b]]),
    }


class Tracker:
    """Delay-aware multi-target EKF tracker (mode "delay_aware").

    Use: `ingest(frame)` for every received NodeFrame (any order), then
    `step(t_now)` to process what arrived, and `tracks_at(t)` for the state
    extrapolated to `t`.
    """

    mode = "delay_aware"

    def __init__(
        self,
        cfg: TrackerConfig,
        fusion: FusionParams | None = None,
        *,
        solver: Callable | None = None,
        clock: ClockOffsets | None = None,
    ) -> None:
        self.cfg = cfg
        self.fusion = fusion or fusion_params(cfg)
        self.solver = solver
        self.clock = clock or ClockOffsets.from_config(cfg)
        self._noise = process_noises(cfg)
        self._rates = switching_rates(cfg)
        # the same model sets in the compiled kernels' form (imm.ModelSet)
        self._models = {c: imm.ModelSet.of(self._noise[c], self._rates[c]) for c in (PERSON, ROBOT)}
        self._pending: list[NodeFrame] = []
        # frames at their corrected capture stamps, snapshots for re-filtering (delay_compensation)
        self._history = CaptureHistory(cfg.fusion_window_s, cfg.history_s, cfg.max_latency_s)
        self._state = _State()
        self._fresh_group = True  # the group being processed gives clock evidence (first time processed)
        self.counters: dict[str, int] = {
            "frames": 0,
            "too_late": 0,
            "refilters": 0,
            "groups": 0,
            "births": 0,
            "deletions": 0,
        }

    # ------------------------------------------------------------------ input
    def ingest(self, frame: NodeFrame) -> None:
        """Queue a received frame (its `arrival` on the CL clock feeds the clock estimator)."""
        self.clock.observe_arrival(frame.node_id, frame.stamp, frame.arrival)
        self._pending.append(frame)

    def step(self, t_now: float) -> None:
        """Process every queued frame (re-filtering as needed) and prune history older than `t_now - history_s`."""
        self.clock.maybe_update(t_now)
        history = self._history
        new = []
        for f in self._pending:
            t = self.clock.correct(f.node_id, f.stamp)
            if history.late(t, t_now):
                self.counters["too_late"] += 1
                continue
            e = history.insert(t, f)
            if e is None:
                continue  # duplicate
            new.append(e)
            self.counters["frames"] += 1
        self._pending.clear()
        if new:
            self._refilter_from(min(e.t for e in new))
        history.prune(history.horizon(t_now))

    # --------------------------------------------------------------- output
    def tracks_at(self, t: float, *, confirmed_only: bool = False) -> TrackSet:
        """Tracks extrapolated (CVTR prediction, without changing the filter) to time `t`."""
        st = self._state
        # published: updated within output_coast_s of the newest data (a lost track coasting away is
        # kept for re-association up to coast_timeout_s, but not shown)
        newest = st.t if st.t is not None else t
        trs = [
            tr
            for tr in st.tracks
            if (tr.confirmed or not confirmed_only)
            and t - tr.last_update <= self._timeout(tr) + _TIME_EPS_S
            and newest - tr.last_update <= self.cfg.output_coast_s + _TIME_EPS_S
        ]
        if not trs or st.t is None:
            return TrackSet.empty(t)
        dt = float(t) - st.t
        Xo = Po = None
        for c in (PERSON, ROBOT):
            idx = [k for k, tr in enumerate(trs) if tr.cls == c]
            if idx:
                _, _, _, x, P = imm.predict_combined(*_stack_models([trs[k] for k in idx]), dt, self._models[c])
                if len(idx) == len(trs):  # one class only: the kernel's output is the result
                    Xo, Po = x, P
                    break
                if Xo is None:
                    Xo, Po = np.empty((len(trs), 5)), np.empty((len(trs), 5, 5))
                Xo[idx], Po[idx] = x, P
        return TrackSet(
            float(t),
            np.array([tr.track_id for tr in trs], np.int64),
            np.array([tr.cls for tr in trs], np.uint8),
            Xo,
            Po,
            np.array([tr.confirmed for tr in trs], bool),
            np.array([tr.last_update for tr in trs], float),
        )

    @property
    def time(self) -> float | None:
        """Capture time (CL clock) of the newest data processed."""
        return self._state.t

    # ------------------------------------------------------------- internals
    def _timeout(self, tr: Track) -> float:
        return self.cfg.coast_timeout_s if tr.confirmed else self.cfg.tentative_timeout_s

    def _refilter_from(self, t_new: float) -> None:
        """Apply the data from corrected stamp `t_new` on: roll back to the snapshot before the first
        group it changes, if any, and (re-)process every group from there in capture order."""
        restored, groups = self._history.rewind(t_new)
        if restored is not None:
            self.counters["refilters"] += 1
            self._state = restored
        for group in groups:
            # clock evidence only from groups not seen before (a re-filter must not count it twice)
            keys, self._fresh_group = self._history.begin(group, self._state)
            self._process(group, keys)

    def _fuse(self, frames: list[NodeFrame], stamps: list[float]) -> Detections:
        return fuse_frames(frames, stamps, self.fusion, self.solver)

    def _process(self, group: list[Entry], keys: tuple) -> None:
        """One group: predict to its time, associate, update, birth, delete."""
        self.counters["groups"] += 1
        det = self._history.fused_detections(group, keys, self._fuse)
        st = self._state
        t = det.stamp
        cfg = self.cfg
        batches = self._predict_all(st.tracks, None if st.t is None else t - st.t)
        st.t = t
        R_pos = det.position_cov
        matched_det = np.zeros(det.n, bool)
        pairs: list[tuple[Track, int]] = []
        yaw_gates: list[tuple[int, float]] = []  # per pair: the yaw gate's outcome and innovation
        # per class, its tracks' predicted states x (K, 5), P (K, 5, 5): position x[:, :2], P[:, :2, :2]
        for c, (trs, x, P) in batches.items():
            rows, cols = associate_tracks(x, P, det.position, R_pos, det.cls, c, gate_chi2=cfg.gate_chi2)
            pairs.extend(zip([trs[r] for r in rows.tolist()], cols.tolist()))  # cols: matched detection rows
            yaw_gates.extend(_yaw_gates(x, P, rows, det, cols, cfg.yaw_gate_chi2))
            matched_det[cols] = True
        if pairs:
            self._update_all(pairs, yaw_gates, det, t)
        self._births(det, matched_det, len(pairs), t)
        self._delete_lost(t)

    def _births(self, det: Detections, matched_det: np.ndarray, n_pairs: int, t: float) -> None:
        """A tentative track for every detection no track matched (matched_det (N,), n_pairs pairs)
        that scores at least birth_min_score and lies outside the gate of every existing track of its
        class: one inside is a second detection of that object (e.g. a node's split or duplicate
        person), not a new one."""
        st, cfg = self._state, self.cfg
        # a detection is in at most one pair: none is unmatched when every one is
        unmatched = np.flatnonzero(~matched_det).tolist() if n_pairs < det.n else []
        taken = [tr for tr in st.tracks if tr.hits > 1] if unmatched else []
        for j in unmatched:
            if det.score[j] < cfg.birth_min_score:
                continue
            same = [tr for tr in taken if tr.cls == det.cls[j]]
            if same:
                d2, _ = mahalanobis_cost(
                    np.array([tr.x[:2] for tr in same]),
                    np.array([tr.P[:2, :2] for tr in same]),
                    det.position[j : j + 1],
                    det.position_cov[j : j + 1],
                )
                if float(d2.min()) <= cfg.gate_chi2:
                    continue
            st.tracks.append(self._birth(det, j, t, st.next_id))
            st.next_id += 1
            self.counters["births"] += 1

    def _delete_lost(self, t: float) -> None:
        """Delete the tracks not updated within their timeout at `t`, whose position sd exceeds
        max_pos_sigma_m, or whose state is not finite."""
        keep = []
        for tr in self._state.tracks:
            stale = t - tr.last_update > self._timeout(tr)
            lost = _sqrt(max(tr.P.item(0, 0), tr.P.item(1, 1))) > self.cfg.max_pos_sigma_m
            if stale or lost or not all(map(math.isfinite, tr.x.tolist())):
                self.counters["deletions"] += 1
                continue
            keep.append(tr)
        self._state.tracks = keep

    def _birth(self, det: Detections, j: int, t: float, tid: int) -> Track:
        cfg = self.cfg
        yaw_ok = bool(det.yaw_valid[j])
        x = np.array([det.position[j, 0], det.position[j, 1], det.yaw[j] if yaw_ok else 0.0, 0.0, 0.0])
        P = np.zeros((5, 5))
        P[:2, :2] = det.position_cov[j]
        P[2, 2] = det.yaw_var[j] if yaw_ok else _UNKNOWN_YAW_VAR
        P[3, 3] = cfg.init_speed_sigma**2
        P[4, 4] = cfg.init_omega_sigma**2
        M = len(self._noise[int(det.cls[j])])
        tr = Track(tid, int(det.cls[j]), (), hits=1, confirmed=cfg.confirm_hits <= 1, born=t, last_update=t)
        tr.set_models(np.repeat(x[None], M, 0), np.repeat(P[None], M, 0), np.full(M, 1.0 / M))
        return tr

    def _predict_all(self, tracks: list[Track], dt: float | None) -> dict[int, tuple[list[Track], np.ndarray, np.ndarray]]:
        """IMM prediction of every track by dt (None: not predicted, no filter time yet), batched per class.

        Returns per class present: its tracks (in `tracks` order) and their combined states
        x (K, 5), P (K, 5, 5) (the kernel's batch output, which association reuses).
        """
        batches = {}
        for c in (PERSON, ROBOT):
            trs = [tr for tr in tracks if tr.cls == c]
            if not trs:
                continue
            if dt is None:
                x, P = np.array([tr.x for tr in trs]), np.array([tr.P for tr in trs])
            else:
                xs, Ps, mu, x, P = imm.predict_combined(*_stack_models(trs), dt, self._models[c])
                _scatter(trs, xs, Ps, mu, x, P)
            batches[c] = (trs, x, P)
        return batches

    def _yaw_usable(self, tr: Track, gate: int, nu_yaw: float) -> bool:
        """Yaw gate: an innovation beyond yaw_gate_chi2 (a front/back flip) updates position only.

        gate, nu_yaw: the outcome and the yaw innovation of the track's pair (`_yaw_gates`).
        Four rejections in a row mean the track's heading is wrong, not the
        detections: reversed by pi (the motion-preserving flip) if they
        disagree by about pi, else the heading variance is opened.
        """
        if gate == _tk.YAW_NONE:
            return False
        if gate == _tk.YAW_WITHIN:
            tr.yaw_rejects = 0
            return True
        tr.yaw_rejects += 1
        if tr.yaw_rejects < _YAW_REJECTS_TO_REVISE:
            return False
        if abs(_wrap(nu_yaw - np.pi)) < _FLIP_TOL_RAD:
            self._flip(tr)
        else:
            Ps = tr.Ps.copy()
            Ps[:, 2, 2] = np.maximum(Ps[:, 2, 2], _OPENED_YAW_VAR)
            tr.set_models(tr.xs, Ps, tr.mu)
        tr.yaw_rejects = 0
        return True

    def _update_all(self, pairs: list[tuple[Track, int]], yaw_gates: list[tuple[int, float]], det: Detections,
                    t: float) -> None:
        """EKF/IMM update of every matched (track, detection) pair, batched; yaw_gates: per pair, the
        yaw gate's outcome and innovation at the predicted state (`_yaw_gates`)."""
        cfg = self.cfg
        # clock evidence (clock.py): a node's detection against another node's two detections of the
        # same track that bracket it in time, interpolated; the tracks' detection history
        # (`Track.recent`) feeds only this evidence: not kept without clock estimation
        # (`ClockOffsets.estimate`, fixed for a tracker's life)
        if self.clock.estimate:
            self.clock.observe_tracks(pairs, det.members, self._fresh_group)
        # what the yaw gate of every pair means first (`_yaw_usable`: it may flip a track's heading
        # or open its yaw variance; each pair touches only its own track)
        yaw_ok = [self._yaw_usable(tr, gate, nu) for (tr, _), (gate, nu) in zip(pairs, yaw_gates)]
        # measurement of pair n (imm.update_detections): z = [position, yaw], R = blockdiag(position
        # cov, yaw var) of its detection; position only (yaw not usable): no yaw innovation (z_yaw =
        # each model's own yaw) and no yaw information (R_yaw = _NO_YAW_VAR)
        trs = [tr for tr, _ in pairs]
        # batched per class (people and the robot run IMMs of different sizes)
        for c in (PERSON, ROBOT):
            rows = [n for n, tr in enumerate(trs) if tr.cls == c]
            if not rows:
                continue
            batch = [trs[n] for n in rows]
            xs1, Ps1, mu1, x, P, _ = imm.update_detections(
                *_stack_models(batch), det.position, det.position_cov, det.yaw, det.yaw_var,
                [pairs[n][1] for n in rows], [yaw_ok[n] for n in rows], _NO_YAW_VAR,
            )
            _scatter(batch, xs1, Ps1, mu1, x, P)
        for tr in trs:
            # canonical heading: a track clearly moving backwards has its yaw reversed
            v = tr.x.item(3)
            if v < -_BACKWARD_MIN_SPEED_MPS and v < -_BACKWARD_SIGMAS * _sqrt(tr.P.item(3, 3)):
                self._flip(tr)
            tr.hits += 1
            tr.last_update = max(tr.last_update, t)
            if not tr.confirmed and tr.hits >= cfg.confirm_hits:
                tr.confirmed = True

    @staticmethod
    def _flip(tr: Track) -> None:
        # into new arrays: snapshots share the track's arrays (Track.copy)
        xs, Ps = tr.xs.copy(), tr.Ps.copy()
        for j in range(xs.shape[0]):
            xs[j], Ps[j] = ekf.flip_heading(xs[j], Ps[j])
        tr.set_models(xs, Ps, tr.mu)
