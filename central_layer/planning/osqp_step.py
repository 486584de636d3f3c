"""One OSQP solve per planner step within a real-time iteration budget.

OSQP is set up once (``setup``: the fixed sparsity pattern and representative data); each step
``load`` writes the new data vectors (P.x, A.x, q, l, u) into it and warm-starts the primal at the
nominal trajectory and the dual at the last kept dual, and ``run`` solves with at most
``osqp.max_iter`` ADMM iterations:

    solved      status "solved", or the budget ran out (max_iter reached / solved inaccurate)
                and the iterate's primal residual is <= ``osqp.accept_prim_res``
    dual kept   the iterate is finite and solved or out of budget: the next step's (nearly equal)
                QP starts from it, so a hard QP converges over a few steps instead of stalling one
    else        the dual restarts from zero
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from schemas.config.planning import OSQPSettings

_OUT_OF_BUDGET = (osqp.SolverStatus.OSQP_MAX_ITER_REACHED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)


@dataclass
class OSQPOutcome:
    """z ``(n,)`` the primal iterate (None if OSQP returned none), status OSQP's status string, solved
    (usable, see the module docstring), iterations ADMM iterations spent, solve_s the wall time of
    OSQP's solve() alone [s]."""

    z: np.ndarray | None
    status: str
    solved: bool
    iterations: int
    solve_s: float


class OSQPStep:
    """OSQP with a per-step iteration budget, warm start and dual hand-over (module docstring)."""

    def __init__(self, P: sp.csc_matrix, q: np.ndarray, A: sp.csc_matrix, l: np.ndarray, u: np.ndarray,
                 settings: OSQPSettings):
        self.settings = settings
        self.m = A.shape[0]
        o = settings
        self.solver = osqp.OSQP()
        self.solver.setup(
            P, q, A, l, u, verbose=False, warm_starting=True, polishing=o.polish, eps_abs=o.eps_abs,
            eps_rel=o.eps_rel, max_iter=o.max_iter, adaptive_rho=o.adaptive_rho, rho=o.rho,
            adaptive_rho_interval=o.adaptive_rho_interval, check_termination=o.check_termination,
        )
        self._y: np.ndarray | None = None
        # (primal, dual) warm start of the last load(), for a bare re-solve of the same QP (timing bench)
        self.last_warm_start: tuple[np.ndarray, np.ndarray] | None = None

    def load(self, Px: np.ndarray, q: np.ndarray, Ax: np.ndarray, l: np.ndarray, u: np.ndarray,
             z_warm: np.ndarray) -> None:
        """New data vectors (Px, Ax in the setup's CSC order) and the warm start: primal ``z_warm (n,)``,
        dual the kept one (zeros if none)."""
        self.solver.update(q=q, l=l, u=u, Px=Px, Ax=Ax)
        if self._y is not None:
            self.solver.warm_start(x=z_warm, y=self._y)
        else:
            self.solver.warm_start(x=z_warm, y=np.zeros(self.m))
        self.last_warm_start = (z_warm, self._y if self._y is not None else np.zeros(self.m))

    def run(self) -> OSQPOutcome:
        """Solve within the budget; accept or reject the iterate and keep its dual (module docstring)."""
        t0 = time.perf_counter()
        res = self.solver.solve(raise_error=False)
        solve_s = time.perf_counter() - t0
        z = res.x
        finite = z is not None and np.isfinite(z).all() and np.isfinite(res.y).all()
        st = res.info.status_val
        out_of_budget = st in _OUT_OF_BUDGET
        solved = finite and (st == osqp.SolverStatus.OSQP_SOLVED
                             or (out_of_budget and res.info.prim_res <= self.settings.accept_prim_res))
        self._y = res.y.copy() if finite and (solved or out_of_budget) else None
        return OSQPOutcome(z=z, status=str(res.info.status), solved=bool(solved), iterations=int(res.info.iter),
                           solve_s=solve_s)
