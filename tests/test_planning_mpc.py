"""The redesigned MPC (`qp_layout`, one builder per block, `osqp_step`) builds bitwise the QP the
monolithic MPC of before the #14 redesign built (`tests/planning_mpc_before.py`), and solves it to
bitwise the same plan; the layout's blocks tile the QP; the OSQP step's accept/reject rule."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from central_layer.planning.mpc import SocialMPC
from central_layer.planning.osqp_step import OSQPStep
from central_layer.planning.prediction import predict_cvtr
from central_layer.planning.ps_field import PersonalSpaceField, SymmetricField
from central_layer.planning.qp_layout import QPLayout
from central_layer.planning.reference import Route
from schemas.config.planning import MPCConfig, OSQPSettings, PSFieldConfig, RobotConfig
from schemas.config.world import CorridorSegment, HallwayConfig
from schemas.geometry import HallwayGeometry
from tests.planning_mpc_before import SocialMPCBefore

ROUTE = [[1.5, 0.0], [14.25, 0.0], [14.25, 8.5]]
STRAIGHT = HallwayConfig(segments=[CorridorSegment(x_min=0.0, x_max=30.0, y_min=-1.75, y_max=1.75)])

CASES = {
    "proposed": dict(),
    "mpc_pf": dict(field="symmetric"),
    "reverse_allowed": dict(cfg=dict(allow_reverse=True)),
    "no_human_rows": dict(cfg=dict(max_constrained_humans=0)),
    "no_inner_corners": dict(hallway=STRAIGHT),
    "short_horizons": dict(cfg=dict(n_p=7, n_c=3, max_constrained_humans=3)),
    "control_horizon_1": dict(cfg=dict(n_p=5, n_c=1)),
}


def _pair(field="ps", cfg=None, hallway=None):
    robot, ps = RobotConfig(), PSFieldConfig()
    mpc_cfg = MPCConfig(**(cfg or {}))
    geom = HallwayGeometry.from_config(hallway or HallwayConfig())
    if field == "ps":
        f, w = PersonalSpaceField(ps.s_xx, ps.s_yy, ps.k), mpc_cfg.ps_weight
    else:
        f, w = SymmetricField(1.13), 15.0
    return (SocialMPC(robot, mpc_cfg, f, geom, w), SocialMPCBefore(robot, mpc_cfg, f, geom, w))


def _assert_same_qp(a, b):
    for x, y, name in zip(a, b, ("P", "q", "A", "l", "u")):
        if hasattr(x, "indptr"):
            for part in ("data", "indices", "indptr"):
                assert np.array_equal(getattr(x, part), getattr(y, part)), f"{name}.{part} differs"
            assert x.shape == y.shape
        else:
            assert np.array_equal(x, y), f"{name} differs"


def _steps(mpc, n_steps, seed):
    """Closed-loop inputs of a sequence of steps: humans near and far (0 to 12), guesses, steering
    feed-forward or none, reversing recovery, forward_only, braking clearance."""
    rng = np.random.default_rng(seed)
    cfg = mpc.cfg
    route = Route.from_waypoints(ROUTE, turn_radius=2.5, v_ref=0.55, accel=0.25, yaw_rate_cap=0.2, v_start=0.1,
                                 axles=(1.2, 1.2), steer_rate=np.pi / 24)
    x = np.array([rng.uniform(2.5, 12.0), rng.uniform(-0.6, 0.6), rng.normal(0, 0.15)])
    u = np.array([rng.uniform(0, 0.6), rng.uniform(0, 0.6), rng.normal(0, 0.05), rng.normal(0, 0.05)])
    for k in range(n_steps):
        H = int(rng.choice([0, 1, 3, 12]))
        humans = np.column_stack([x[0] + rng.uniform(-3, 8, H), rng.uniform(-1.5, 1.5, H),
                                  rng.uniform(-np.pi, np.pi, H), rng.uniform(0, 1.2, H), rng.normal(0, 0.2, H)])
        s = route.project(x[:2], max(0.0, x[0] - 1.5))
        ref, v, st = route.horizon(s, cfg.n_p, cfg.t_s)
        if k % 4 == 3:
            v = -0.25 * np.ones_like(v)  # backing out
        guess = None if k % 3 == 0 else np.clip(u + 0.02 * rng.normal(size=(cfg.n_c, 4)), -0.7, 0.7)
        yield dict(x0=x.copy(), u_prev=u.copy(), ref=ref, v_ref=v, humans_pred=predict_cvtr(humans, cfg.n_p, cfg.t_s),
                   u_guess=guess, steer_ref=st if k % 2 else None,
                   reverse_speed=0.25 if k % 4 == 3 else None, forward_only=k % 5 == 4,
                   extra=0.3 * (k % 3 == 2))
        x = x + np.array([0.05, rng.normal(0, 0.05), rng.normal(0, 0.02)])
        u = np.clip(u + 0.05 * rng.normal(size=4), -0.7, 0.7)


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_qp_matrices_warm_starts_and_plans_are_bitwise_those_of_the_monolithic_mpc(case):
    new, old = _pair(**CASES[case])
    P, q, A, l, u = new._setup_data()
    _assert_same_qp((P, q, A, l, u), old.setup_qp)
    for k, args in enumerate(_steps(new, 16, seed=sum(map(ord, case)))):
        extra = args.pop("extra")
        new.extra_clearance_m = old.extra_clearance_m = extra
        a = new.solve(**args)
        b = old.solve(**args)
        _assert_same_qp(new.qp_matrices(), old.qp_matrices())
        for x, y in zip(new.last_warm_start, old.last_warm_start):
            assert np.array_equal(x, y), f"step {k}: warm start differs"
        assert (a.status, a.solved, a.iterations) == (b.status, b.solved, b.iterations), f"step {k}"
        assert np.array_equal(a.u_seq, b.u_seq) and np.array_equal(a.x_pred, b.x_pred), f"step {k}: plan differs"


def test_a_changed_block_is_caught_by_the_comparison():
    """The comparison can fail: one weight changed in the new MPC only changes P."""
    new, old = _pair()
    args = next(_steps(new, 1, seed=0))
    args.pop("extra")
    new.base.Px[new.p_slot["s"]] *= 1.0 + 1e-15
    new.solve(**args)
    old.solve(**args)
    with pytest.raises(AssertionError, match="P.data differs"):
        _assert_same_qp(new.qp_matrices(), old.qp_matrices())


def test_layout_blocks_tile_the_decision_vector_and_the_rows():
    lay = QPLayout(n_p=20, n_c=10, n_vertices=1, n_humans=8)
    for blocks, total in ((lay.var, lay.n), (lay.row, lay.m)):
        ends = [b.offset for b in blocks.values()] + [total]
        assert ends[0] == 0 and all(b.end == nxt for b, nxt in zip(blocks.values(), ends[1:]))
    assert [b.size for b in lay.var.values()] == [60, 40, 20, 20]
    assert (lay.row["wall"].size, lay.row["vtx"].size, lay.row["hum"].size) == (160, 20, 160)
    assert lay.x(19, 2) == 59 and lay.u(0, 0) == 60 and lay.s(0) == 100 and lay.e(19) == 139
    np.testing.assert_array_equal(lay.iu, np.minimum(np.arange(20), 9))


def test_every_constraint_row_and_variable_has_an_entry_in_the_patterns():
    mpc, _ = _pair()
    A, P = mpc.A0.tocsr(), mpc.P0.tocsc()
    assert (np.diff(A.indptr) > 0).all()          # no empty row
    assert (np.diff(P.indptr) > 0).all()          # every variable is in the cost (strictly convex QP)
    for name, slots in mpc.a_slot.items():
        assert slots.size and len(np.unique(slots)) == slots.size, name
    assert len(np.unique(np.concatenate([s.ravel() for s in mpc.a_slot.values()]))) == A.nnz


def test_osqp_step_accepts_a_budget_spent_iterate_only_within_accept_prim_res_and_hands_over_its_dual():
    """20 iterations leave this QP's primal residual at ~3e-3: used with accept_prim_res 5e-3, not with
    1e-3; its dual seeds the next solve either way. An infeasible QP drops the dual."""
    P = sp.csc_matrix(np.diag([1.0, 1.0]))
    A = sp.csc_matrix(np.array([[1.0, 1.0], [1.0, -1.0]]))
    q, l, u = np.array([-1.0, -1.0]), np.array([1.0, -0.5]), np.array([1.0, 0.5])
    tight = dict(eps_abs=1e-9, eps_rel=1e-9, check_termination=1)
    for accept, expect in ((1e-3, False), (5e-3, True)):
        step = OSQPStep(P, q, A, l, u, OSQPSettings(max_iter=20, accept_prim_res=accept, **tight))
        step.load(P.data, q, A.data, l, u, np.zeros(2))
        out = step.run()
        assert out.status == "maximum iterations reached" and out.iterations == 20
        assert out.solved is expect
        y = step.last_warm_start[1].copy()
        step.load(P.data, q, A.data, l, u, np.zeros(2))
        assert not np.array_equal(step.last_warm_start[1], y)  # the spent budget's dual, not zeros
    converged = OSQPStep(P, q, A, l, u, OSQPSettings(max_iter=10000, **tight))
    converged.load(P.data, q, A.data, l, u, np.zeros(2))
    out = converged.run()
    assert out.status == "solved" and out.solved
    np.testing.assert_allclose(out.z, [0.5, 0.5], atol=1e-6)
    A_bad = sp.csc_matrix(np.array([[1.0, 1.0], [1.0, 1.0]]))
    bad = OSQPStep(P, q, A_bad, np.array([1.0, 3.0]), np.array([1.0, 3.0]), OSQPSettings(max_iter=10000, **tight))
    bad.load(P.data, q, A_bad.data, np.array([1.0, 3.0]), np.array([1.0, 3.0]), np.zeros(2))
    out = bad.run()
    assert not out.solved and "infeasible" in out.status
    bad.load(P.data, q, A_bad.data, np.array([1.0, 3.0]), np.array([1.0, 3.0]), np.zeros(2))
    assert not bad.last_warm_start[1].any()  # dual restarted from zero
