"""Socially-aware MPC of the bed (paper eqs. 16-23) as one sparse QP in OSQP.

Decision vector z = [x_1..x_Np (3 each), u_0..u_{Nc-1} (4 each), s_1..s_Np, e_1..e_Np]:
predicted states, control moves (u_k = u_{Nc-1} for k >= Nc), one wall slack and one
human-clearance slack per step (the layout, with every row block: `qp_layout.QPLayout`). Each step
the problem is linearised around a nominal trajectory (the previous plan shifted by one step,
rolled out through the nonlinear model from the current state: a real-time-iteration SQP) and
solved once. The cost blocks, in this order (also the order in which their terms are summed
into P and q):

    min  sum_k (x_k - r_k)^T Q (x_k - r_k)                                    (J2, tracking)
       + prox sum_k |x_k - xbar_k|^2                                           (trust region)
       + sum_k J1_k(x_k)                   PS field, Gauss-Newton convexified (PSD)       (J1)
       + sum_j T ((v_f - v_ref)^2 + (v_r - v_ref)^2) + R |d_j - d_ff,j|^2        (J3)
       + sum_j (u_j - u_{j-1})^T W (u_j - u_{j-1})     (u_{-1} = last applied input)  (rate)
       + sum_k rho_s s_k^2 + mu_s s_k + rho_e e_k^2 + mu_e e_k,  mu = 10 sqrt(rho)    (slacks)
         (10 = LINEAR_SLACK_GAIN)

and the constraint row blocks, in this order:

    dyn    x_{k+1} = xbar_{k+1} + A_k (x_k - xbar_k) + B_k (u_k - ubar_k)        (linearised eqs. 8-11)
    ub     |u_j| <= u_max, lo_j <= v_j <= min(v_max, v_ref,j + margin)
    rate   |u_j - u_{j-1}| <= du
    ns     |h(ubar_j) + grad h(ubar_j) (u_j - ubar_j)| <= no-slip bound - margin    (first-order no-slip)
    wall   footprint corners inside their hallway rectangle (linearised in psi), - s_k
    vtx    inner wall corners outside the footprint (linearised), - s_k
    hum    dist(footprint, human_{k,j}) >= r_h + c_min - e_k for the nearest humans (linearised
           signed rectangle-point distance)
    s_pos, e_pos    s_k >= 0, e_k >= 0

A block's constant part, if it has one, is built once into the base data at construction
(``_tracking_weights``, ``_proximal_weights``, ... ``_slack_rows``); the part that changes, if any,
by one builder per step (``_tracking_cost``, ``_proximal_cost``, ``_field_cost``, ... ``_human_rows``);
both lists run in the order above. OSQP is set up once; every step only the data vectors (P.x, A.x, q, l,
u) change and are written straight into the fixed CSC pattern through slot maps computed at
construction (`qp_layout.SparsityPattern`). The rollout, J1 and the clearance rows
are compiled (`qp_kernel`). Each step has a real-time budget of ``osqp.max_iter`` ADMM
iterations (`osqp_step.OSQPStep`): a step that spends it hands its dual to the next step's
nearly equal QP (so hard QPs converge over a few steps instead of stalling one) and its iterate
is used only if its constraint violation is within ``osqp.accept_prim_res``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from dataclasses import field as dc_field

import numpy as np
import scipy.sparse as sp

from central_layer.planning import qp_kernel
from central_layer.planning.osqp_step import OSQPOutcome, OSQPStep
from central_layer.planning.ps_field import PersonalSpaceField, SymmetricField
from central_layer.planning.qp_layout import QPLayout, SparsityPattern
from schemas import kinematics as kin
from schemas.config.planning import MPCConfig, RobotConfig
from schemas.geometry import HallwayGeometry, footprint_border_points, footprint_corners_body, wrap_angle

# OSQP's infinity (OSQP_INFTY): a bound at or beyond it is no bound.
INF = 1e30
# Second-order remainder of h(u) over one plan's input changes (|dv| <= 0.2 m/s, |dd| <= 0.03 rad
# around the nominal) is below 0.005 m/s; this margin [m/s] keeps the true |h(u)| within the bound.
NO_SLIP_MARGIN = 0.01
# Only humans whose footprint distance is below this [m] are constrained (the others' rows are inactive).
HUMAN_ACTIVE_RANGE_M = 3.0
# Only inner wall corners nearer the nominal footprint than this [m] are constrained: the bed moves at
# most v_max N_p T_s = 1.4 m in one plan, so a farther corner cannot be reached, and its linearised
# face row would only cut the plan off where the linearisation in psi is far from exact.
VERTEX_ACTIVE_RANGE_M = 2.0
# Added to a body-frame coordinate [m] before taking its sign, so that an exactly central corner
# picks a face (+1) instead of np.sign(0) = 0, which would empty its row.
SIGN_TIE_M = 1e-12
# A human's field is negligible where it has fallen below 1 / this of its peak: the Gaussian
# exp(-d^2 / (2 sigma^2)) does beyond d = sigma sqrt(2 ln 1e3) ~ 3.7 sigma, from any footprint point.
FIELD_NEGLIGIBLE_RATIO = 1e3
# Linear slack penalty mu = this * sqrt(rho) beside the quadratic rho s^2 (exact-penalty flavour):
# the quadratic alone prices a small violation at ~0 (rho s^2 << s); the linear term makes a wall or
# human violation cost from the first millimetre [dimensionless gain; mu in cost per m].
LINEAR_SLACK_GAIN = 10.0
# Setup values of the entries written every step (any nonzero keeps them in OSQP's pattern). OSQP
# computes its Ruiz scaling from the setup data and keeps it for every update, so these values shape
# the iterates and are part of the MPC's definition: Jacobian entries of order T_s |v| ...
SETUP_JACOBIAN = 1e-3
# ... and unit-normal / gradient-sign entries.
SETUP_UNIT = 1.0
# The upper triangle of a step's (3, 3) state block in P, in (row, col) order.
_TRIU = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
_TRIU_DIAG = [0, 3, 5]   # positions of (0, 0), (1, 1), (2, 2) in _TRIU


@dataclass
class MPCSolution:
    """u_seq ``(N_c, 4)``, x_pred ``(N_p + 1, 3)`` (nonlinear rollout of u_seq from x0),
    status (OSQP's status string), solved, iterations (ADMM), timings [ms]."""

    u_seq: np.ndarray
    x_pred: np.ndarray
    status: str
    solved: bool
    iterations: int
    timings_ms: dict = dc_field(default_factory=dict)


@dataclass
class QPData:
    """The data vectors of one QP: Px (P's upper triangle) and Ax in the CSC slot order of the
    layout's patterns, q ``(n,)``, l and u ``(m,)``."""

    Px: np.ndarray
    q: np.ndarray
    Ax: np.ndarray
    l: np.ndarray
    u: np.ndarray

    def copy(self) -> "QPData":
        return QPData(self.Px.copy(), self.q.copy(), self.Ax.copy(), self.l.copy(), self.u.copy())


@dataclass
class Nominal:
    """The linearisation point of one step: x0 ``(3,)``, u_prev ``(4,)`` (clipped to the box), u_lo
    ``(4,)`` lower input bound, ubar ``(N_c, 4)`` nominal moves, u_steps ``(N_p, 4)`` the move of each
    step, xbar ``(N_p + 1, 3)`` rollout with A ``(N_p, 3, 3)``, B ``(N_p, 3, 4)`` along it; xs = xbar[1:]
    and its heading's cos, sin ``(N_p,)``."""

    x0: np.ndarray
    u_prev: np.ndarray
    u_lo: np.ndarray
    ubar: np.ndarray
    u_steps: np.ndarray
    xbar: np.ndarray
    A: np.ndarray
    B: np.ndarray
    xs: np.ndarray
    c: np.ndarray
    s: np.ndarray


def _cost_pattern(lay: QPLayout) -> tuple[sp.csc_matrix, dict]:
    """P's upper-triangle pattern and its slots: x (N_p, 6) state blocks (`_TRIU`), u (N_c, 4) move
    diagonals, u_next (N_c - 1, 4) between consecutive moves, s and e (N_p,) slack diagonals."""
    pp = SparsityPattern((lay.n, lay.n))
    kk, jj, ii4, tri = np.arange(lay.n_p), np.arange(lay.n_c), np.arange(4), np.array(_TRIU)
    ids = dict(
        x=pp.add(lay.x(kk[:, None], tri[None, :, 0]), lay.x(kk[:, None], tri[None, :, 1])),
        u=pp.add(lay.u(jj[:, None], ii4[None]), lay.u(jj[:, None], ii4[None])),
        u_next=pp.add(lay.u(jj[:-1, None], ii4[None]), lay.u(jj[1:, None], ii4[None])),
        s=pp.add(lay.s(kk), lay.s(kk)),
        e=pp.add(lay.e(kk), lay.e(kk)),
    )
    P0 = pp.finish()
    return P0, {k: pp.slots(v) for k, v in ids.items()}


def _constraint_pattern(lay: QPLayout) -> tuple[sp.csc_matrix, dict]:
    """A's pattern and its slots, by row block (module docstring; shapes in the comments)."""
    pa = SparsityPattern((lay.m, lay.n))
    R = {k: b.offset for k, b in lay.row.items()}
    Np, V, Hc = lay.n_p, lay.n_vertices, lay.n_humans
    kk, kp, jj, ii3, ii4 = np.arange(Np), np.arange(1, Np), np.arange(lay.n_c), np.arange(3), np.arange(4)
    ids = dict(
        dyn_I=pa.add(R["dyn"] + 3 * kk[:, None] + ii3[None], lay.x(kk[:, None], ii3[None])),            # (Np,3) +1
        dyn_prev=pa.add(R["dyn"] + 3 * kp[:, None] + ii3[None], lay.x(kp[:, None] - 1, ii3[None])),     # (Np-1,3) -1
        dyn_psi=pa.add(R["dyn"] + 3 * kp[:, None] + np.arange(2)[None], lay.x(kp[:, None] - 1, 2)),    # (Np-1,2)
        dyn_B=pa.add(R["dyn"] + 3 * kk[:, None, None] + ii3[None, :, None],
                     lay.u(lay.iu[:, None, None], ii4[None, None])),                                   # (Np,3,4)
        ub=pa.add(R["ub"] + 4 * jj[:, None] + ii4[None], lay.u(jj[:, None], ii4[None])),                # (Nc,4)
        rate=pa.add(R["rate"] + 4 * jj[:, None] + ii4[None], lay.u(jj[:, None], ii4[None])),            # (Nc,4)
        rate_prev=pa.add(R["rate"] + 4 * jj[1:, None] + ii4[None], lay.u(jj[1:, None] - 1, ii4[None])),  # (Nc-1,4)
        ns=pa.add(R["ns"] + jj[:, None], lay.u(jj[:, None], ii4[None])),                                 # (Nc,4)
    )
    wrow = R["wall"] + 8 * kk[:, None, None] + 2 * ii4[None, :, None] + np.arange(2)[None, None, :]     # (Np,4,2)
    ids.update(wall_pos=pa.add(wrow, lay.x(kk[:, None, None], np.arange(2)[None, None, :])),
               wall_psi=pa.add(wrow, lay.x(kk[:, None, None], 2)), wall_s=pa.add(wrow, lay.s(kk[:, None, None])))
    if V:
        vrow = R["vtx"] + V * kk[:, None, None] + np.arange(V)[None, :, None]                        # (Np,V,1)
        ids.update(vtx=pa.add(vrow, lay.x(kk[:, None, None], ii3[None, None, :])),                    # (Np,V,3)
                   vtx_s=pa.add(vrow[..., 0], lay.s(kk[:, None])))                                    # (Np,V)
    if Hc:
        hrow = R["hum"] + Hc * kk[:, None, None] + np.arange(Hc)[None, :, None]                      # (Np,Hc,1)
        ids.update(hum=pa.add(hrow, lay.x(kk[:, None, None], ii3[None, None, :])),                    # (Np,Hc,3)
                   hum_e=pa.add(hrow[..., 0], lay.e(kk[:, None])))                                    # (Np,Hc)
    ids.update(s_pos=pa.add(R["s_pos"] + kk, lay.s(kk)), e_pos=pa.add(R["e_pos"] + kk, lay.e(kk)))
    A0 = pa.finish()
    return A0, {k: pa.slots(v) for k, v in ids.items()}


class SocialMPC:
    """The MPC with a pluggable human field (``PersonalSpaceField`` or ``SymmetricField``)."""

    def __init__(self, robot: RobotConfig, cfg: MPCConfig, field, hallway: HallwayGeometry, field_weight: float):
        self.robot, self.cfg, self.field, self.hallway = robot, cfg, field, hallway
        # added to the human clearance (m) by the planner's braking-distance mode ([safety] mode "constraint")
        self.extra_clearance_m = 0.0
        self.field_weight = float(field_weight)
        self.Np, self.Nc = cfg.n_p, cfg.n_c
        self.l_f, self.l_r, self.t_s = robot.l_f, robot.l_r, cfg.t_s
        self.body_pts = np.ascontiguousarray(
            footprint_border_points(robot.length_m, robot.width_m, robot.footprint_spacing_m), dtype=float)
        self.corners = footprint_corners_body(robot.length_m, robot.width_m)
        self.vertices = hallway.inner_corners
        self._field_kind, self._field_params = _field_kernel_args(field)
        self.field_cutoff = _field_cutoff(field, robot)
        self.u_max = np.array([robot.v_max, robot.v_max, robot.steer_max, robot.steer_max])
        self.u_min = -self.u_max.copy()
        if not cfg.allow_reverse:
            self.u_min[:2] = 0.0
        self.du = np.array(robot.rate_bounds_per_step(cfg.t_s))
        self.Hc = cfg.max_constrained_humans
        self.layout = QPLayout(self.Np, self.Nc, len(self.vertices), self.Hc)
        self.iu = self.layout.iu
        self.P0, self.p_slot = _cost_pattern(self.layout)
        self.A0, self.a_slot = _constraint_pattern(self.layout)
        self.base = QPData(np.zeros(len(self.P0.data)), np.zeros(self.layout.n), np.zeros(len(self.A0.data)),
                           np.zeros(self.layout.m), np.zeros(self.layout.m))
        for build in (self._tracking_weights, self._proximal_weights, self._speed_steering_weights,
                      self._rate_weights, self._slack_costs, self._fixed_dynamics, self._fixed_input_box,
                      self._fixed_rates, self._fixed_walls, self._fixed_vertices, self._fixed_humans,
                      self._slack_rows):
            build(self.base)
        self.osqp = OSQPStep(*self._setup_data(), cfg.osqp)
        self._last_qp: QPData | None = None

    @property
    def solver(self):
        """The underlying ``osqp.OSQP`` (set up once)."""
        return self.osqp.solver

    @property
    def last_warm_start(self):
        """(primal, dual) warm start of the last step's solve."""
        return self.osqp.last_warm_start

    # ---------------------------------------------------------------- fixed data, module docstring order
    def _tracking_weights(self, qp: QPData) -> None:
        """J2: 2 Q on the state diagonals."""
        qp.Px[self.p_slot["x"][:, _TRIU_DIAG]] = 2.0 * np.array(self.cfg.q)

    def _proximal_weights(self, qp: QPData) -> None:
        """Trust region: + 2 prox on the state diagonals."""
        qp.Px[self.p_slot["x"][:, _TRIU_DIAG]] += 2.0 * self.cfg.prox_weight

    def _speed_steering_weights(self, qp: QPData) -> None:
        """J3: 2 T on the wheel speeds, 2 R on the steering angles of every move."""
        qp.Px[self.p_slot["u"]] = 2.0 * np.array([self.cfg.t, self.cfg.t, self.cfg.r, self.cfg.r])[None]

    def _rate_weights(self, qp: QPData) -> None:
        """Rate: 2 W on a move's diagonal per difference it is in (two, one for the last), -2 W between
        consecutive moves."""
        w = np.array(self.cfg.rate_weight)
        rate_count = np.where(np.arange(self.Nc) < self.Nc - 1, 2.0, 1.0)[:, None]
        qp.Px[self.p_slot["u"]] += 2.0 * w[None] * rate_count
        qp.Px[self.p_slot["u_next"]] = -2.0 * w[None]

    def _slack_costs(self, qp: QPData) -> None:
        """Slacks: 2 rho on the diagonal, mu = LINEAR_SLACK_GAIN sqrt(rho) linear."""
        cfg, var = self.cfg, self.layout.var
        qp.Px[self.p_slot["s"]] = 2.0 * cfg.wall_slack_weight
        qp.Px[self.p_slot["e"]] = 2.0 * cfg.human_slack_weight
        qp.q[var["s"].range] = LINEAR_SLACK_GAIN * cfg.wall_slack_weight ** 0.5
        qp.q[var["e"].range] = LINEAR_SLACK_GAIN * cfg.human_slack_weight ** 0.5

    def _fixed_dynamics(self, qp: QPData) -> None:
        """dyn: +1 on x_{k+1}, -1 on x_k (the rest per step)."""
        qp.Ax[self.a_slot["dyn_I"]] = 1.0
        qp.Ax[self.a_slot["dyn_prev"]] = -1.0

    def _fixed_input_box(self, qp: QPData) -> None:
        """ub: identity rows, u_min <= u_j <= u_max (the wheel speeds' bounds per step)."""
        r = self.layout.row["ub"].range
        qp.Ax[self.a_slot["ub"]] = 1.0
        qp.l[r] = np.tile(self.u_min, self.Nc)
        qp.u[r] = np.tile(self.u_max, self.Nc)

    def _fixed_rates(self, qp: QPData) -> None:
        """rate: u_j - u_{j-1} in [-du, du] for j >= 1 (j = 0 against u_prev per step)."""
        ro = self.layout.row["rate"].offset
        qp.Ax[self.a_slot["rate"]] = 1.0
        qp.Ax[self.a_slot["rate_prev"]] = -1.0
        qp.l[ro + 4:ro + 4 * self.Nc] = -np.tile(self.du, self.Nc - 1)
        qp.u[ro + 4:ro + 4 * self.Nc] = np.tile(self.du, self.Nc - 1)

    def _fixed_walls(self, qp: QPData) -> None:
        """wall: - s_k, one-sided (upper bounds per step)."""
        qp.Ax[self.a_slot["wall_s"]] = -1.0
        self._unbounded(qp, "wall")

    def _fixed_vertices(self, qp: QPData) -> None:
        """vtx: - s_k, one-sided (upper bounds per step)."""
        if self.layout.n_vertices:
            qp.Ax[self.a_slot["vtx_s"]] = -1.0
        self._unbounded(qp, "vtx")

    def _fixed_humans(self, qp: QPData) -> None:
        """hum: - e_k, one-sided (upper bounds per step; none while nobody is constrained)."""
        if self.Hc:
            qp.Ax[self.a_slot["hum_e"]] = -1.0
        self._unbounded(qp, "hum")

    def _slack_rows(self, qp: QPData) -> None:
        """s_pos, e_pos: 0 <= s_k, 0 <= e_k."""
        for name in ("s_pos", "e_pos"):
            qp.Ax[self.a_slot[name]] = 1.0
            qp.l[self.layout.row[name].range] = 0.0
            qp.u[self.layout.row[name].range] = INF

    def _unbounded(self, qp: QPData, name: str) -> None:
        qp.l[self.layout.row[name].range] = -INF
        qp.u[self.layout.row[name].range] = INF

    def _setup_data(self):
        """OSQP's setup: the base data with the per-step entries at SETUP_JACOBIAN / SETUP_UNIT."""
        P = self.P0.copy()
        P.data = self.base.Px.copy()
        A = self.A0.copy()
        A.data = self.base.Ax.copy()
        for name, value in (("dyn_B", SETUP_JACOBIAN), ("ns", SETUP_UNIT), ("wall_pos", SETUP_UNIT),
                            ("dyn_psi", SETUP_JACOBIAN), ("wall_psi", SETUP_JACOBIAN), ("vtx", SETUP_UNIT),
                            ("hum", SETUP_UNIT)):
            if name in self.a_slot:
                A.data[self.a_slot[name]] = value
        return P, self.base.q, A, self.base.l, self.base.u

    # ---------------------------------------------------------------- one step
    def nominal_inputs(self, u_prev: np.ndarray, u_guess: np.ndarray | None) -> np.ndarray:
        """Nominal control moves ``(N_c, 4)``: the guess (shifted previous plan) or u_prev held."""
        if u_guess is None:
            return np.repeat(np.asarray(u_prev, float)[None], self.Nc, 0)
        return np.asarray(u_guess, dtype=float).reshape(self.Nc, 4)

    def solve(self, x0, u_prev, ref, v_ref, humans_pred, u_guess=None, steer_ref=None,
              reverse_speed: float | None = None, forward_only: bool = False) -> MPCSolution:
        """One MPC step.

        x0 ``(3,)`` current state, u_prev ``(4,)`` last applied input, ref ``(N_p, 3)`` reference
        states for steps 1..N_p, v_ref ``(N_p,)`` wheel-speed reference, humans_pred
        ``(N_p, H, 3)`` predicted [x, y, yaw], u_guess ``(N_c, 4)`` nominal moves (shifted previous plan),
        steer_ref ``(>= N_c, 2)`` feed-forward steering of the route's curvature (R penalises d - steer_ref;
        zeros = the paper's steering-magnitude term), reverse_speed [m/s]: wheel speeds down to
        -(reverse_speed + speed_margin) are allowed even without ``allow_reverse`` (wedge recovery);
        forward_only: wheel speeds >= 0 even with ``allow_reverse`` (see ``input_lower_bound``).
        """
        t0 = time.perf_counter()
        nom = self._linearise(x0, u_prev, u_guess, reverse_speed, forward_only)
        t1 = time.perf_counter()
        qp, u_lo_seq = self._build(nom, ref, v_ref, humans_pred, steer_ref)
        t2 = time.perf_counter()
        self.osqp.load(qp.Px, qp.q, qp.Ax, qp.l, qp.u, self._warm_primal(nom))
        t3 = time.perf_counter()
        out = self.osqp.run()
        t4 = t3 + out.solve_s  # the bare solve; judging the iterate counts as post
        self._last_qp = qp
        u_seq, x_pred = self._plan(out, nom, u_lo_seq)
        t5 = time.perf_counter()
        ms = lambda a, b_: 1e3 * (b_ - a)
        return MPCSolution(
            u_seq=u_seq, x_pred=x_pred, status=out.status, solved=out.solved, iterations=out.iterations,
            timings_ms=dict(linearise=ms(t0, t1), build=ms(t1, t2), update=ms(t2, t3), solve=ms(t3, t4),
                            total=ms(t0, t4), post=ms(t4, t5)),
        )

    def _linearise(self, x0, u_prev, u_guess, reverse_speed, forward_only) -> Nominal:
        """The nominal moves (clipped to the box), their rollout from x0 and the Jacobians along it."""
        x0 = np.asarray(x0, dtype=float)
        u_prev = np.clip(np.asarray(u_prev, dtype=float), -self.u_max, self.u_max)
        u_lo = self.input_lower_bound(reverse_speed, forward_only)
        ubar = np.clip(self.nominal_inputs(u_prev, u_guess), u_lo, self.u_max)
        u_steps = np.ascontiguousarray(ubar[self.iu])             # (Np,4)
        xbar, A, B = self.linearised_rollout(x0, u_steps)
        xs = xbar[1:]                                             # (Np,3) nominal x_1..x_Np
        return Nominal(x0, u_prev, u_lo, ubar, u_steps, xbar, A, B, xs, np.cos(xs[:, 2]), np.sin(xs[:, 2]))

    def _build(self, nom: Nominal, ref, v_ref, humans_pred, steer_ref) -> tuple[QPData, np.ndarray]:
        """This step's QP data: the base plus every block's per-step part, in the module docstring's
        order; also the lower input bounds ``(N_c, 4)`` the plan is clipped to."""
        qp = self.base.copy()
        hp = np.ascontiguousarray(humans_pred, dtype=float).reshape(self.Np, -1, 3)
        v_ref = np.asarray(v_ref, float)
        self._tracking_cost(qp, nom, ref)
        self._proximal_cost(qp, nom)
        self._field_cost(qp, nom, hp)
        self._speed_steering_cost(qp, v_ref, steer_ref)
        self._rate_cost(qp, nom)
        self._dynamics_rows(qp, nom)
        u_lo_seq = self._input_box_rows(qp, nom, v_ref)
        self._rate_rows(qp, nom)
        self._no_slip_rows(qp, nom)
        self._wall_rows(qp, nom)
        self._vertex_rows(qp, nom)
        self._human_rows(qp, nom, hp)
        return qp, u_lo_seq

    # ---------------------------------------------------------------- per-step costs
    def _state_q(self, qp: QPData) -> np.ndarray:
        """q's state block as an ``(N_p, 3)`` view."""
        return qp.q[self.layout.var["x"].range].reshape(self.Np, 3)

    def _move_q(self, qp: QPData) -> np.ndarray:
        """q's move block as an ``(N_c, 4)`` view."""
        return qp.q[self.layout.var["u"].range].reshape(self.Nc, 4)

    def _tracking_cost(self, qp: QPData, nom: Nominal, ref) -> None:
        """J2: q_x = -2 Q r, the reference heading unwrapped to within pi of the nominal."""
        r = np.array(ref, dtype=float).reshape(self.Np, 3)
        r[:, 2] = nom.xs[:, 2] + wrap_angle(r[:, 2] - nom.xs[:, 2])
        self._state_q(qp)[:] = -2.0 * np.array(self.cfg.q) * r

    def _proximal_cost(self, qp: QPData, nom: Nominal) -> None:
        """Trust region: q_x -= 2 prox xbar."""
        self._state_q(qp)[:] -= 2.0 * self.cfg.prox_weight * nom.xs

    def _field_cost(self, qp: QPData, nom: Nominal, hp: np.ndarray) -> None:
        """J1 convexified (Gauss-Newton, `qp_kernel.field_gauss_newton` on the footprint border points): P_x += H,
        q_x += g - H xbar. Humans whose field stays below 1 / FIELD_NEGLIGIBLE_RATIO on the footprint
        over the whole horizon (beyond field_cutoff) add nothing."""
        g_ps, H_ps = np.empty((self.Np, 3)), np.empty((self.Np, 3, 3))
        qp_kernel.field_gauss_newton(nom.xs, self.body_pts, hp, self._field_kind, self._field_params,
                                     self.field_weight, self.field_cutoff, g_ps, H_ps)
        slot = self.p_slot["x"]
        qp.Px[slot] = qp.Px[slot] + H_ps[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
        qx = self._state_q(qp)
        qx += g_ps
        qx -= np.einsum("kij,kj->ki", H_ps, nom.xs)

    def _speed_steering_cost(self, qp: QPData, v_ref: np.ndarray, steer_ref) -> None:
        """J3: q_v = -2 T v_ref, q_d = -2 R d_ff (0 without steer_ref)."""
        qu = self._move_q(qp)
        qu[:, 0:2] = -2.0 * self.cfg.t * v_ref[:self.Nc, None]
        if steer_ref is not None:
            qu[:, 2:4] = -2.0 * self.cfg.r * np.asarray(steer_ref, float)[:self.Nc]

    def _rate_cost(self, qp: QPData, nom: Nominal) -> None:
        """Rate: the first move's difference to the last applied input, q_u0 += -2 W u_prev."""
        self._move_q(qp)[0] += -2.0 * np.array(self.cfg.rate_weight) * nom.u_prev

    # ---------------------------------------------------------------- per-step constraint rows
    def _dynamics_rows(self, qp: QPData, nom: Nominal) -> None:
        """dyn: x_{k+1} - A_k x_k - B_k u_k = xbar_{k+1} - A_k xbar_k - B_k ubar_k (x_0 = xbar_0 fixed)."""
        qp.Ax[self.a_slot["dyn_psi"]] = -nom.A[1:, 0:2, 2]
        qp.Ax[self.a_slot["dyn_B"]] = -nom.B
        rhs = nom.xbar[1:] - np.einsum("kij,kj->ki", nom.B, nom.u_steps)
        rhs[1:] -= np.einsum("kij,kj->ki", nom.A[1:], nom.xbar[1:-1])
        r = self.layout.row["dyn"].range
        qp.l[r] = rhs.ravel()
        qp.u[r] = rhs.ravel()

    def _input_box_rows(self, qp: QPData, nom: Nominal, v_ref: np.ndarray) -> np.ndarray:
        """ub: wheel speeds in [lo_j, cap_j]: cap = min(v_max, v_ref + margin) (the profile is a speed
        limit; cap = 0 where v_ref < 0, backing out), lo = u_lo; both relaxed to what the rate bound
        reaches from u_prev so the box stays feasible: cap_j >= max(u_prev) - du (j + 1),
        lo_j <= min(u_prev) + du (j + 1). Returns the lower bounds ``(N_c, 4)``."""
        Nc, u_lo, u_prev = self.Nc, nom.u_lo, nom.u_prev
        reach = self.du[0] * (np.arange(Nc) + 1)
        vr = v_ref[:Nc]
        cap = np.minimum(self.u_max[0], np.where(vr < 0, 0.0, vr + self.cfg.speed_margin))
        cap = np.maximum(cap, np.maximum(u_lo[0], np.max(u_prev[:2]) - reach))
        lo = np.minimum(u_lo[0], np.min(u_prev[:2]) + reach)
        u_lo_seq = np.tile(u_lo, (Nc, 1))
        u_lo_seq[:, :2] = lo[:, None]
        ru = self.layout.row["ub"].offset
        qp.u[ru:ru + 4 * Nc:4] = cap
        qp.u[ru + 1:ru + 4 * Nc:4] = cap
        qp.l[ru:ru + 4 * Nc:4] = lo
        qp.l[ru + 1:ru + 4 * Nc:4] = lo
        return u_lo_seq

    def _rate_rows(self, qp: QPData, nom: Nominal) -> None:
        """rate: the first move within du of the last applied input."""
        rr = self.layout.row["rate"].offset
        qp.l[rr:rr + 4] = nom.u_prev - self.du
        qp.u[rr:rr + 4] = nom.u_prev + self.du

    def _no_slip_rows(self, qp: QPData, nom: Nominal) -> None:
        """ns: |h(ubar) + grad h(ubar) (u - ubar)| <= b,  b = no_slip_bound - NO_SLIP_MARGIN."""
        gh = kin.no_slip_gradient(nom.ubar)
        hb = kin.no_slip_residual(nom.ubar)
        qp.Ax[self.a_slot["ns"]] = gh
        off = np.sum(gh * nom.ubar, 1) - hb
        b = self.cfg.no_slip_bound - NO_SLIP_MARGIN
        r = self.layout.row["ns"].range
        qp.l[r] = off - b
        qp.u[r] = off + b

    def _wall_rows(self, qp: QPData, nom: Nominal) -> None:
        """wall: each corner stays in the rectangle where it has most room (nearest wall per axis),
        linearised in psi: sign (p + off(psi)) <= sign bound + s_k."""
        c, s, xs, cb, margin = nom.c, nom.s, nom.xs, self.corners, self.cfg.wall_margin_m
        offx = c[:, None] * cb[:, 0] - s[:, None] * cb[:, 1]                  # (Np,4)
        offy = s[:, None] * cb[:, 0] + c[:, None] * cb[:, 1]
        doffx, doffy = -offy, offx
        cw = np.stack([xs[:, 0:1] + offx, xs[:, 1:2] + offy], -1)             # (Np,4,2)
        rect = self.hallway.rects[self.hallway.best_rect(cw)]                 # (Np,4,4)
        lo = rect[..., [0, 2]] + margin
        hi = rect[..., [1, 3]] - margin
        sign = np.where(hi - cw < cw - lo, 1.0, -1.0)                         # (Np,4,2)
        bound = np.where(sign > 0, hi, lo)
        off2 = np.stack([offx, offy], -1)
        doff2 = np.stack([doffx, doffy], -1)
        qp.Ax[self.a_slot["wall_pos"]] = sign
        qp.Ax[self.a_slot["wall_psi"]] = sign * doff2
        qp.u[self.layout.row["wall"].range] = (sign * bound - sign * (off2 - doff2 * xs[:, None, 2:3])).ravel()

    def _vertex_rows(self, qp: QPData, nom: Nominal) -> None:
        """vtx: each inner wall corner within VERTEX_ACTIVE_RANGE_M stays outside the footprint grown
        by the wall margin, beyond the face it is nearest (linearised): -sig grad b . x <= ... + s_k."""
        if not self.layout.n_vertices:
            return
        c, s, xs = nom.c, nom.s, nom.xs
        dv = self.vertices[None, :, :] - xs[:, None, 0:2]                      # (Np,V,2)
        vbx = c[:, None] * dv[..., 0] + s[:, None] * dv[..., 1]
        vby = -s[:, None] * dv[..., 0] + c[:, None] * dv[..., 1]
        ha, hw = 0.5 * self.robot.length_m, 0.5 * self.robot.width_m
        ex, ey = np.abs(vbx) - ha, np.abs(vby) - hw
        face_x = ex > ey
        sig = np.where(face_x, np.sign(vbx + SIGN_TIE_M), np.sign(vby + SIGN_TIE_M))
        half = np.where(face_x, ha, hw) + self.cfg.wall_margin_m
        bbar = np.where(face_x, vbx, vby)
        cN, sN = np.broadcast_to(c[:, None], vbx.shape), np.broadcast_to(s[:, None], vbx.shape)
        grad = np.where(face_x[..., None], np.stack([-cN, -sN, vby], -1), np.stack([sN, -cN, -vbx], -1))
        qp.Ax[self.a_slot["vtx"]] = -sig[..., None] * grad
        rhs_v = -half + sig * (bbar - np.einsum("kvi,ki->kv", grad, xs))
        near = np.hypot(np.maximum(ex, 0), np.maximum(ey, 0)) < VERTEX_ACTIVE_RANGE_M
        qp.u[self.layout.row["vtx"].range] = np.where(near, rhs_v, INF).ravel()

    def _human_rows(self, qp: QPData, nom: Nominal, hp: np.ndarray) -> None:
        """hum: clearance rows of the nearest Hc humans per step (`qp_kernel.human_clearance_rows`),
        need = r_h + human_clearance_m + extra_clearance_m."""
        if not (self.Hc and hp.shape[1]):
            return
        vals, ub = np.empty((self.Np, self.Hc, 3)), np.empty((self.Np, self.Hc))
        qp_kernel.human_clearance_rows(nom.xs, hp, 0.5 * self.robot.length_m, 0.5 * self.robot.width_m,
                                       self.robot.human_radius_m + self.cfg.human_clearance_m
                                       + self.extra_clearance_m,
                                       HUMAN_ACTIVE_RANGE_M, INF, vals, ub)
        qp.Ax[self.a_slot["hum"]] = vals
        qp.u[self.layout.row["hum"].range] = ub.ravel()

    # ---------------------------------------------------------------- warm start and result
    def _warm_primal(self, nom: Nominal) -> np.ndarray:
        """Primal warm start ``(n,)``: the nominal states and moves, zero slacks."""
        zw = np.zeros(self.layout.n)
        zw[self.layout.var["x"].range] = nom.xs.ravel()
        zw[self.layout.var["u"].range] = nom.ubar.ravel()
        return zw

    def _plan(self, out: OSQPOutcome, nom: Nominal, u_lo_seq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u_seq ``(N_c, 4)``, x_pred ``(N_p + 1, 3)``): the solved moves clipped to the box and their
        rollout, or the nominal moves and rollout when the step did not solve."""
        if not out.solved:
            return nom.ubar, nom.xbar
        u_seq = np.clip(out.z[self.layout.var["u"].range].reshape(self.Nc, 4), u_lo_seq, self.u_max)
        return u_seq, self.linearised_rollout(nom.x0, np.ascontiguousarray(u_seq[self.iu]))[0]

    def input_lower_bound(self, reverse_speed: float | None = None, forward_only: bool = False) -> np.ndarray:
        """Lower input bound ``(4,)``: -u_max, wheel speeds >= 0 without ``allow_reverse`` or with
        ``forward_only``, and >= -(reverse_speed + speed_margin) when a reverse speed is given (that wins)."""
        if reverse_speed is None:
            if not forward_only:
                return self.u_min
            lo = self.u_min.copy()
            lo[:2] = np.maximum(lo[:2], 0.0)
            return lo
        lo = self.u_min.copy()
        lo[:2] = np.maximum(-self.u_max[:2], min(lo[0], -(reverse_speed + self.cfg.speed_margin)))
        return lo

    def linearised_rollout(self, x0: np.ndarray, u_steps: np.ndarray):
        """Nominal rollout from x0 ``(3,)`` under u_steps ``(N_p, 4)`` and the Jacobians along it:
        (xbar ``(N_p + 1, 3)``, A ``(N_p, 3, 3)``, B ``(N_p, 3, 4)``) (`qp_kernel.linearised_rollout`)."""
        n = len(u_steps)
        xbar, A, B = np.empty((n + 1, 3)), np.empty((n, 3, 3)), np.empty((n, 3, 4))
        qp_kernel.linearised_rollout(x0, u_steps, self.l_f, self.l_r, self.t_s, kin.STEER_EPS, xbar, A, B)
        return xbar, A, B

    def qp_matrices(self):
        """The last QP as scipy matrices (P upper triangle, q, A, l, u) for tests and benchmarks."""
        if self._last_qp is None:
            raise RuntimeError("no QP has been built yet: call solve() first")
        qp = self._last_qp
        P = self.P0.copy()
        P.data = qp.Px.copy()
        A = self.A0.copy()
        A.data = qp.Ax.copy()
        return P, qp.q.copy(), A, qp.l.copy(), qp.u.copy()


def _field_cutoff(field, robot: RobotConfig) -> float:
    """Distance [m] CG -> human beyond which the field is negligible on every footprint point:
    reach sqrt(2 ln FIELD_NEGLIGIBLE_RATIO) + half the footprint's diagonal, reach = the field's
    largest length scale."""
    reach = max(getattr(field, "s_xx", 0.0), getattr(field, "sigma", 0.0), getattr(field, "s_yy", 0.0))
    return reach * np.sqrt(2.0 * np.log(FIELD_NEGLIGIBLE_RATIO)) + 0.5 * np.hypot(robot.length_m, robot.width_m)


def _field_kernel_args(field) -> tuple[int, np.ndarray]:
    """(kind, params ``(3,)``) of a human field for `qp_kernel.field_gauss_newton`."""
    if isinstance(field, PersonalSpaceField):
        return qp_kernel.FIELD_ASYMMETRIC, np.array([field.s_xx, field.s_yy, field.k], float)
    if isinstance(field, SymmetricField):
        return qp_kernel.FIELD_SYMMETRIC, np.array([field.sigma, 0.0, 0.0], float)
    raise TypeError(f"unsupported human field {type(field).__name__}: expected PersonalSpaceField or SymmetricField")
