"""Frozen copy of `central_layer.planning.mpc.SocialMPC` as it was before the #14 redesign (commit
9c11db7: one 157-line ``__init__`` and one 159-line ``solve``), kept as the refactor's proof:
`tests/test_planning_mpc.py` builds the QP with this and with the redesigned MPC for a set of
states and requires the matrices, warm starts and solutions to be bitwise equal.

Unchanged but for this docstring, the class name, and one added line recording the setup data
(``self.setup_qp``). Do not edit: when the MPC's mathematics changes on purpose, delete this file
and its test instead.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field as dc_field

import numpy as np
import osqp
import scipy.sparse as sp

from schemas import kinematics as kin
from central_layer.planning import qp_kernel
from schemas.geometry import HallwayGeometry, wrap_angle, footprint_border_points, footprint_corners_body
from central_layer.planning.ps_field import PersonalSpaceField, SymmetricField
from schemas.config.planning import MPCConfig, RobotConfig

INF = 1e30
# Second-order remainder of h(u) over one plan's input changes (|dv| <= 0.2 m/s, |dd| <= 0.03 rad
# around the nominal) is below 0.005 m/s; this margin keeps the true |h(u)| within the bound.
NO_SLIP_MARGIN = 0.01
# Only humans whose footprint distance is below this are constrained (the others' rows are inactive).
HUMAN_ACTIVE_RANGE_M = 3.0
_TRIU = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]


@dataclass
class MPCSolution:
    """u_seq ``(N_c, 4)``, x_pred ``(N_p + 1, 3)`` (nonlinear rollout of u_seq from x0),
    status (OSQP's status string), solved, cost J1+J2+J3 of the QP model, timings [ms]."""

    u_seq: np.ndarray
    x_pred: np.ndarray
    status: str
    solved: bool
    iterations: int
    timings_ms: dict = dc_field(default_factory=dict)


class _Pattern:
    """Collects (row, col) entries in groups and maps each entry to its CSC data slot."""

    def __init__(self, shape):
        self.shape = shape
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.n = 0

    def add(self, rows, cols) -> np.ndarray:
        r, c = np.broadcast_arrays(np.asarray(rows), np.asarray(cols))
        ids = np.arange(self.n, self.n + r.size).reshape(r.shape)
        self.rows.append(r.ravel())
        self.cols.append(c.ravel())
        self.n += r.size
        return ids

    def finish(self):
        rows = np.concatenate(self.rows)
        cols = np.concatenate(self.cols)
        m = sp.csc_matrix((np.arange(1, self.n + 1, dtype=float), (rows, cols)), shape=self.shape)
        m.sort_indices()
        if m.nnz != self.n:
            raise RuntimeError("internal error: duplicate entries in the QP sparsity pattern")
        pos = np.empty(self.n, dtype=np.int64)
        pos[m.data.astype(np.int64) - 1] = np.arange(self.n)
        return m, pos


class SocialMPCBefore:
    """The MPC with a pluggable human field (``PersonalSpaceField`` or ``SymmetricField``)."""

    def __init__(self, robot: RobotConfig, cfg: MPCConfig, field, hallway: HallwayGeometry, field_weight: float):
        self.robot, self.cfg, self.field, self.hallway = robot, cfg, field, hallway
        # added to the human clearance (m) by the planner's braking-distance mode ([safety] mode "constraint")
        self.extra_clearance_m = 0.0
        self.field_weight = float(field_weight)
        Np, Nc = cfg.n_p, cfg.n_c
        self.Np, self.Nc = Np, Nc
        self.l_f, self.l_r, self.t_s = robot.l_f, robot.l_r, cfg.t_s
        self.body_pts = np.ascontiguousarray(
            footprint_border_points(robot.length_m, robot.width_m, robot.footprint_spacing_m), dtype=float)
        self.corners = footprint_corners_body(robot.length_m, robot.width_m)
        self.vertices = hallway.inner_corners
        self._field_kind, self._field_params = _field_kernel_args(field)
        reach = max(getattr(field, "s_xx", 0.0), getattr(field, "sigma", 0.0), getattr(field, "s_yy", 0.0))
        self.field_cutoff = reach * np.sqrt(2.0 * np.log(1e3)) + 0.5 * np.hypot(robot.length_m, robot.width_m)
        V = len(self.vertices)
        self.u_max = np.array([robot.v_max, robot.v_max, robot.steer_max, robot.steer_max])
        self.du = np.array(robot.rate_bounds_per_step(cfg.t_s))
        self.iu = np.minimum(np.arange(Np), Nc - 1)  # control move used at step k -> x_{k+1}
        nx, nu, ns = 3 * Np, 4 * Nc, Np
        self.nx, self.nu, self.ns = nx, nu, ns
        Hc = cfg.max_constrained_humans
        self.Hc = Hc
        n = nx + nu + 2 * ns
        X = lambda k, i: 3 * k + i          # state x_{k+1} component i  (k = 0..Np-1)
        U = lambda j, i: nx + 4 * j + i     # control move j component i
        S = lambda k: nx + nu + k
        E = lambda k: nx + nu + ns + k
        kk = np.arange(Np)
        jj = np.arange(Nc)
        ii3, ii4 = np.arange(3), np.arange(4)

        # ---- P (upper triangle) ----
        pp = _Pattern((n, n))
        tri = np.array(_TRIU)
        g_px = pp.add(X(kk[:, None], tri[None, :, 0]), X(kk[:, None], tri[None, :, 1]))          # (Np, 6)
        g_pu = pp.add(U(jj[:, None], ii4[None]), U(jj[:, None], ii4[None]))                     # (Nc, 4)
        g_puo = pp.add(U(jj[:-1, None], ii4[None]), U(jj[1:, None], ii4[None]))                 # (Nc-1, 4)
        g_ps = pp.add(S(kk), S(kk))                                                             # (Np,)
        g_pe = pp.add(E(kk), E(kk))
        self.P0, pos = pp.finish()
        self.p_px = pos[g_px]
        w = np.array(cfg.rate_weight)
        px = np.zeros(pp.n)
        u_diag = np.array([cfg.t, cfg.t, cfg.r, cfg.r])
        rate_count = np.where(jj < Nc - 1, 2.0, 1.0)[:, None]
        px[pos[g_pu]] = 2.0 * u_diag[None] + 2.0 * w[None] * rate_count
        px[pos[g_puo]] = -2.0 * w[None]
        px[pos[g_ps]] = 2.0 * cfg.wall_slack_weight
        px[pos[g_pe]] = 2.0 * cfg.human_slack_weight
        self.px_base = px
        self.px_state_const = np.zeros(6)
        qd = 2.0 * np.array(cfg.q) + 2.0 * cfg.prox_weight
        self.px_state_const[[0, 3, 5]] = qd

        # ---- A ----
        r_dyn, r_ub = 0, 3 * Np
        r_rate = r_ub + nu
        r_ns = r_rate + nu
        r_wall = r_ns + Nc
        r_vtx = r_wall + 8 * Np
        r_hum = r_vtx + V * Np
        r_s = r_hum + Hc * Np
        m = r_s + 2 * Np
        self.m = m
        self.rows = dict(dyn=r_dyn, ub=r_ub, rate=r_rate, ns=r_ns, wall=r_wall, vtx=r_vtx, hum=r_hum, s=r_s)
        pa = _Pattern((m, n))
        g_dyn_I = pa.add(r_dyn + 3 * kk[:, None] + ii3[None], X(kk[:, None], ii3[None]))        # (Np,3)  +1
        kp = kk[1:]
        g_dyn_prev = pa.add(r_dyn + 3 * kp[:, None] + ii3[None], X(kp[:, None] - 1, ii3[None]))  # (Np-1,3) -1
        g_dyn_psi = pa.add(r_dyn + 3 * kp[:, None] + np.arange(2)[None], X(kp[:, None] - 1, 2))  # (Np-1,2) -a_i2
        g_dyn_B = pa.add(r_dyn + 3 * kk[:, None, None] + ii3[None, :, None], U(self.iu[:, None, None], ii4[None, None]))  # (Np,3,4)
        g_ub = pa.add(r_ub + 4 * jj[:, None] + ii4[None], U(jj[:, None], ii4[None]))
        g_rate = pa.add(r_rate + 4 * jj[:, None] + ii4[None], U(jj[:, None], ii4[None]))
        g_rate_prev = pa.add(r_rate + 4 * jj[1:, None] + ii4[None], U(jj[1:, None] - 1, ii4[None]))
        g_ns = pa.add(r_ns + jj[:, None], U(jj[:, None], ii4[None]))                            # (Nc,4)
        cc, aa = np.arange(4), np.arange(2)
        wrow = r_wall + 8 * kk[:, None, None] + 2 * cc[None, :, None] + aa[None, None, :]       # (Np,4,2)
        g_wall_pos = pa.add(wrow, X(kk[:, None, None], aa[None, None, :]))
        g_wall_psi = pa.add(wrow, X(kk[:, None, None], 2))
        g_wall_s = pa.add(wrow, S(kk[:, None, None]))
        if V:
            vrow = r_vtx + V * kk[:, None, None] + np.arange(V)[None, :, None]                   # (Np,V,1)
            g_vtx = pa.add(vrow, X(kk[:, None, None], ii3[None, None, :]))                      # (Np,V,3)
            g_vtx_s = pa.add(vrow[..., 0], S(kk[:, None]))                                      # (Np,V)
        if Hc:
            hrow = r_hum + Hc * kk[:, None, None] + np.arange(Hc)[None, :, None]                # (Np,Hc,1)
            g_hum = pa.add(hrow, X(kk[:, None, None], ii3[None, None, :]))                      # (Np,Hc,3)
            g_hum_e = pa.add(hrow[..., 0], E(kk[:, None]))                                      # (Np,Hc)
        g_s = pa.add(r_s + kk, S(kk))
        g_e = pa.add(r_s + Np + kk, E(kk))
        self.A0, pos = pa.finish()
        ax = np.zeros(pa.n)
        ax[pos[g_dyn_I]] = 1.0
        ax[pos[g_dyn_prev]] = -1.0
        ax[pos[g_ub]] = 1.0
        ax[pos[g_rate]] = 1.0
        ax[pos[g_rate_prev]] = -1.0
        ax[pos[g_wall_s]] = -1.0
        ax[pos[g_s]] = 1.0
        ax[pos[g_e]] = 1.0
        if Hc:
            ax[pos[g_hum_e]] = -1.0
        if V:
            ax[pos[g_vtx_s]] = -1.0
        self.a_dyn_psi, self.a_dyn_B, self.a_ns = pos[g_dyn_psi], pos[g_dyn_B], pos[g_ns]
        self.a_wall_pos, self.a_wall_psi = pos[g_wall_pos], pos[g_wall_psi]
        self.a_vtx = pos[g_vtx] if V else None
        self.a_hum = pos[g_hum] if Hc else None
        self.ax_base = ax

        l = np.zeros(m)
        u = np.zeros(m)
        self.u_min = -self.u_max.copy()
        if not cfg.allow_reverse:
            self.u_min[:2] = 0.0
        l[r_ub:r_ub + nu] = np.tile(self.u_min, Nc)
        u[r_ub:r_ub + nu] = np.tile(self.u_max, Nc)
        l[r_rate + 4:r_rate + nu] = -np.tile(self.du, Nc - 1)
        u[r_rate + 4:r_rate + nu] = np.tile(self.du, Nc - 1)
        l[r_wall:r_s] = -INF
        u[r_wall:r_s] = INF
        l[r_hum:r_s] = -INF
        u[r_hum:r_s] = INF
        l[r_s:] = 0.0
        u[r_s:] = INF
        self.l_base, self.u_base = l, u
        q = np.zeros(n)
        q[nx + nu:nx + nu + ns] = 10.0 * cfg.wall_slack_weight ** 0.5  # linear slack penalties (exact-penalty flavour)
        q[nx + nu + ns:] = 10.0 * cfg.human_slack_weight ** 0.5
        self.q_base = q
        self.n = n

        # Setup with representative (nonzero-pattern-preserving) data.
        P = self.P0.copy()
        P.data = self.px_base.copy()
        P.data[self.p_px] = self.px_state_const[None]
        A = self.A0.copy()
        A.data = self.ax_base.copy()
        A.data[self.a_dyn_B] = 1e-3
        A.data[self.a_ns] = 1.0
        A.data[self.a_wall_pos] = 1.0
        A.data[self.a_dyn_psi] = 1e-3
        A.data[self.a_wall_psi] = 1e-3
        if V:
            A.data[self.a_vtx] = 1.0
        if Hc:
            A.data[self.a_hum] = 1.0
        self.setup_qp = (P, q, A, l, u)  # added: the setup data, for the comparison
        o = cfg.osqp
        self.solver = osqp.OSQP()
        self.solver.setup(
            P, q, A, l, u, verbose=False, warm_starting=True, polishing=o.polish, eps_abs=o.eps_abs,
            eps_rel=o.eps_rel, max_iter=o.max_iter, adaptive_rho=o.adaptive_rho, rho=o.rho,
            adaptive_rho_interval=o.adaptive_rho_interval, check_termination=o.check_termination,
        )
        self._y = None
        self._last_qp = None

    # ------------------------------------------------------------------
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
        cfg, Np, Nc = self.cfg, self.Np, self.Nc
        x0 = np.asarray(x0, dtype=float)
        u_prev = np.clip(np.asarray(u_prev, dtype=float), -self.u_max, self.u_max)
        u_lo = self.input_lower_bound(reverse_speed, forward_only)
        ubar = self.nominal_inputs(u_prev, u_guess)
        ubar = np.clip(ubar, u_lo, self.u_max)
        # ---- linearise: nominal rollout + analytic Jacobians ----
        u_steps = np.ascontiguousarray(ubar[self.iu])             # (Np,4)
        xbar, A, B = self.linearised_rollout(x0, u_steps)
        t1 = time.perf_counter()
        # ---- build ----
        xs = xbar[1:]                                             # (Np,3) nominal x_1..x_Np
        c, s = np.cos(xs[:, 2]), np.sin(xs[:, 2])
        hp = np.ascontiguousarray(humans_pred, dtype=float).reshape(Np, -1, 3)
        # J1 convexified (ps_field.convexified_cost on the footprint border points); humans whose
        # field stays below ~1e-3 on the footprint over the whole horizon (beyond field_cutoff) add nothing
        g_ps, H_ps = np.empty((Np, 3)), np.empty((Np, 3, 3))
        qp_kernel.field_gauss_newton(xs, self.body_pts, hp, self._field_kind, self._field_params,
                                     self.field_weight, self.field_cutoff, g_ps, H_ps)

        Px = self.px_base.copy()
        Px[self.p_px] = self.px_state_const[None] + H_ps[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
        q = self.q_base.copy()
        r = np.array(ref, dtype=float).reshape(Np, 3)
        r[:, 2] = xs[:, 2] + wrap_angle(r[:, 2] - xs[:, 2])
        Qd = np.array(cfg.q)
        q[: self.nx] = (-2.0 * Qd * r - 2.0 * cfg.prox_weight * xs + g_ps - np.einsum("kij,kj->ki", H_ps, xs)).ravel()
        qu = np.zeros((Nc, 4))
        qu[:, 0:2] = -2.0 * cfg.t * np.asarray(v_ref, float)[:Nc, None]
        if steer_ref is not None:
            qu[:, 2:4] = -2.0 * cfg.r * np.asarray(steer_ref, float)[:Nc]
        qu[0] += -2.0 * np.array(cfg.rate_weight) * u_prev
        q[self.nx:self.nx + self.nu] = qu.ravel()

        Ax = self.ax_base.copy()
        Ax[self.a_dyn_psi] = -A[1:, 0:2, 2]
        Ax[self.a_dyn_B] = -B
        l = self.l_base.copy()
        u = self.u_base.copy()
        rd = self.rows["dyn"]
        rhs = xbar[1:] - np.einsum("kij,kj->ki", B, u_steps)
        rhs[1:] -= np.einsum("kij,kj->ki", A[1:], xbar[1:-1])
        l[rd:rd + 3 * Np] = rhs.ravel()
        u[rd:rd + 3 * Np] = rhs.ravel()
        # wheel speeds in [lo_j, cap_j]: cap = min(v_max, v_ref + margin) (the profile is a speed limit;
        # cap = 0 where v_ref < 0, backing out), lo = u_lo; both relaxed to what the rate bound reaches
        # from u_prev so the box stays feasible: cap_j >= max(u_prev) - du (j + 1), lo_j <= min(u_prev) + du (j + 1).
        ru = self.rows["ub"]
        reach = self.du[0] * (np.arange(Nc) + 1)
        vr = np.asarray(v_ref, float)[:Nc]
        cap = np.minimum(self.u_max[0], np.where(vr < 0, 0.0, vr + cfg.speed_margin))
        cap = np.maximum(cap, np.maximum(u_lo[0], np.max(u_prev[:2]) - reach))
        lo = np.minimum(u_lo[0], np.min(u_prev[:2]) + reach)
        u_lo_seq = np.tile(u_lo, (Nc, 1))
        u_lo_seq[:, :2] = lo[:, None]
        u[ru:ru + 4 * Nc:4] = cap
        u[ru + 1:ru + 4 * Nc:4] = cap
        l[ru:ru + 4 * Nc:4] = lo
        l[ru + 1:ru + 4 * Nc:4] = lo
        rr = self.rows["rate"]
        l[rr:rr + 4] = u_prev - self.du
        u[rr:rr + 4] = u_prev + self.du
        # no-slip: |h(ubar) + grad h(ubar) (u - ubar)| <= b
        gh = kin.no_slip_gradient(ubar)
        hb = kin.no_slip_residual(ubar)
        Ax[self.a_ns] = gh
        off = np.sum(gh * ubar, 1) - hb
        b = cfg.no_slip_bound - NO_SLIP_MARGIN
        rn = self.rows["ns"]
        l[rn:rn + Nc] = off - b
        u[rn:rn + Nc] = off + b
        # walls: each corner stays in the rectangle where it has most room (nearest wall per axis)
        cb = self.corners
        offx = c[:, None] * cb[:, 0] - s[:, None] * cb[:, 1]                  # (Np,4)
        offy = s[:, None] * cb[:, 0] + c[:, None] * cb[:, 1]
        doffx, doffy = -offy, offx
        cw = np.stack([xs[:, 0:1] + offx, xs[:, 1:2] + offy], -1)             # (Np,4,2)
        rect = self.hallway.rects[self.hallway.best_rect(cw)]                 # (Np,4,4)
        lo = rect[..., [0, 2]] + cfg.wall_margin_m
        hi = rect[..., [1, 3]] - cfg.wall_margin_m
        sign = np.where(hi - cw < cw - lo, 1.0, -1.0)                         # (Np,4,2)
        bound = np.where(sign > 0, hi, lo)
        off2 = np.stack([offx, offy], -1)
        doff2 = np.stack([doffx, doffy], -1)
        Ax[self.a_wall_pos] = sign
        Ax[self.a_wall_psi] = sign * doff2
        rw = self.rows["wall"]
        u[rw:rw + 8 * Np] = (sign * bound - sign * (off2 - doff2 * xs[:, None, 2:3])).ravel()
        if self.a_vtx is not None:
            V = len(self.vertices)
            dv = self.vertices[None, :, :] - xs[:, None, 0:2]                  # (Np,V,2)
            vbx = c[:, None] * dv[..., 0] + s[:, None] * dv[..., 1]
            vby = -s[:, None] * dv[..., 0] + c[:, None] * dv[..., 1]
            ha, hw = 0.5 * self.robot.length_m, 0.5 * self.robot.width_m
            ex, ey = np.abs(vbx) - ha, np.abs(vby) - hw
            face_x = ex > ey
            sig = np.where(face_x, np.sign(vbx + 1e-12), np.sign(vby + 1e-12))
            half = np.where(face_x, ha, hw) + cfg.wall_margin_m
            bbar = np.where(face_x, vbx, vby)
            cN, sN = np.broadcast_to(c[:, None], vbx.shape), np.broadcast_to(s[:, None], vbx.shape)
            grad = np.where(face_x[..., None], np.stack([-cN, -sN, vby], -1), np.stack([sN, -cN, -vbx], -1))
            Ax[self.a_vtx] = -sig[..., None] * grad
            rhs_v = -half + sig * (bbar - np.einsum("kvi,ki->kv", grad, xs))
            near = np.hypot(np.maximum(ex, 0), np.maximum(ey, 0)) < 2.0
            rv = self.rows["vtx"]
            u[rv:rv + V * Np] = np.where(near, rhs_v, INF).ravel()
        if self.Hc and hp.shape[1]:
            self._human_rows(xs, hp, Ax, u)
        t2 = time.perf_counter()
        # ---- update + warm start ----
        self.solver.update(q=q, l=l, u=u, Px=Px, Ax=Ax)
        zw = np.zeros(self.n)
        zw[: self.nx] = xs.ravel()
        zw[self.nx:self.nx + self.nu] = ubar.ravel()
        if self._y is not None:
            self.solver.warm_start(x=zw, y=self._y)
        else:
            self.solver.warm_start(x=zw, y=np.zeros(self.m))
        self.last_warm_start = (zw, self._y if self._y is not None else np.zeros(self.m))
        t3 = time.perf_counter()
        res = self.solver.solve(raise_error=False)
        t4 = time.perf_counter()
        self._last_qp = (Px, q, Ax, l, u)
        status = str(res.info.status)
        z = res.x
        finite = z is not None and np.isfinite(z).all() and np.isfinite(res.y).all()
        st = res.info.status_val
        # Real-time budget: an iterate that ran out of max_iter seeds the next step's (nearly equal) QP
        # through its dual, and is used now only if it violates no constraint by more than accept_prim_res.
        out_of_budget = st in (osqp.SolverStatus.OSQP_MAX_ITER_REACHED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
        solved = finite and (st == osqp.SolverStatus.OSQP_SOLVED
                             or (out_of_budget and res.info.prim_res <= cfg.osqp.accept_prim_res))
        self._y = res.y.copy() if finite and (solved or out_of_budget) else None
        if solved:
            u_seq = np.clip(z[self.nx:self.nx + self.nu].reshape(Nc, 4), u_lo_seq, self.u_max)
            x_pred = self.linearised_rollout(x0, np.ascontiguousarray(u_seq[self.iu]))[0]
        else:
            u_seq = ubar
            x_pred = xbar
        t5 = time.perf_counter()
        ms = lambda a, b_: 1e3 * (b_ - a)
        return MPCSolution(
            u_seq=u_seq, x_pred=x_pred, status=status, solved=bool(solved), iterations=int(res.info.iter),
            timings_ms=dict(linearise=ms(t0, t1), build=ms(t1, t2), update=ms(t2, t3), solve=ms(t3, t4),
                            total=ms(t0, t4), post=ms(t4, t5)),
        )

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

    def _human_rows(self, xs, hp, Ax, u) -> None:
        """Clearance rows of the nearest Hc humans per step (`qp_kernel.human_clearance_rows`)."""
        vals, ub = np.empty((self.Np, self.Hc, 3)), np.empty((self.Np, self.Hc))
        qp_kernel.human_clearance_rows(xs, hp, 0.5 * self.robot.length_m, 0.5 * self.robot.width_m,
                                       self.robot.human_radius_m + self.cfg.human_clearance_m
                                       + self.extra_clearance_m,
                                       HUMAN_ACTIVE_RANGE_M, INF, vals, ub)
        Ax[self.a_hum] = vals
        rh = self.rows["hum"]
        u[rh:rh + self.Hc * self.Np] = ub.ravel()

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
        Px, q, Ax, l, u = self._last_qp
        P = self.P0.copy()
        P.data = Px.copy()
        A = self.A0.copy()
        A.data = Ax.copy()
        return P, q.copy(), A, l.copy(), u.copy()


def _field_kernel_args(field) -> tuple[int, np.ndarray]:
    """(kind, params ``(3,)``) of a human field for `qp_kernel.field_gauss_newton`."""
    if isinstance(field, PersonalSpaceField):
        return qp_kernel.FIELD_ASYMMETRIC, np.array([field.s_xx, field.s_yy, field.k], float)
    if isinstance(field, SymmetricField):
        return qp_kernel.FIELD_SYMMETRIC, np.array([field.sigma, 0.0, 0.0], float)
    raise TypeError(f"unsupported human field {type(field).__name__}: expected PersonalSpaceField or SymmetricField")

