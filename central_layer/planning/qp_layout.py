"""The layout of the MPC's QP: named blocks of the decision vector and of the constraint rows,
and the fixed CSC sparsity pattern whose data slots the per-step builders write.

Decision vector z ``(n,)``, n = 3 N_p + 4 N_c + 2 N_p:

    block  offset            size     holds
    x      0                 3 N_p    x_{k+1} = [X, Y, psi] of steps k = 0..N_p-1
    u      3 N_p             4 N_c    control moves u_j = [v_f, v_r, d_f, d_r], j = 0..N_c-1
    s      3 N_p + 4 N_c     N_p      wall slack of step k
    e      .. + N_p          N_p      human-clearance slack of step k

Constraint rows l <= A z <= u ``(m,)``, in the order of the MPC module's docstring:

    block  size      rows
    dyn    3 N_p     linearised dynamics, 3 per step
    ub     4 N_c     input box (wheel speeds capped by the speed profile), 4 per move
    rate   4 N_c     input rate, 4 per move (u_{-1} = last applied input)
    ns     N_c       first-order no-slip, 1 per move
    wall   8 N_p     footprint corner c (4) in its hallway rectangle, per axis (2), per step
    vtx    V N_p     inner wall corner v outside the footprint, per step (V = inner corners)
    hum    Hc N_p    clearance to the h-th nearest human, per step (Hc = max_constrained_humans)
    s_pos  N_p       s_k >= 0
    e_pos  N_p       e_k >= 0

OSQP is set up once with this pattern; every step only the data vectors change, written
through the slot maps (`SparsityPattern.slots`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class Block:
    """A contiguous named range ``[offset, offset + size)`` of the decision vector or of the rows."""

    name: str
    offset: int
    size: int

    @property
    def end(self) -> int:
        return self.offset + self.size

    @property
    def range(self) -> slice:
        return slice(self.offset, self.end)


def _stack(sizes: list[tuple[str, int]]) -> dict[str, Block]:
    """Blocks laid out one after the other in the given order."""
    out, at = {}, 0
    for name, size in sizes:
        out[name] = Block(name, at, size)
        at += size
    return out


class QPLayout:
    """Variable and row blocks of the MPC's QP for horizons ``n_p``, ``n_c``, ``n_vertices`` inner wall
    corners and ``n_humans`` constrained humans (see the module docstring); built once."""

    def __init__(self, n_p: int, n_c: int, n_vertices: int, n_humans: int):
        self.n_p, self.n_c, self.n_vertices, self.n_humans = n_p, n_c, n_vertices, n_humans
        self.var = _stack([("x", 3 * n_p), ("u", 4 * n_c), ("s", n_p), ("e", n_p)])
        self.row = _stack([("dyn", 3 * n_p), ("ub", 4 * n_c), ("rate", 4 * n_c), ("ns", n_c), ("wall", 8 * n_p),
                           ("vtx", n_vertices * n_p), ("hum", n_humans * n_p), ("s_pos", n_p), ("e_pos", n_p)])
        self.n = self.var["e"].end
        self.m = self.row["e_pos"].end
        self.iu = np.minimum(np.arange(n_p), n_c - 1)  # control move used at step k -> x_{k+1}

    # column indices (broadcasting over array arguments)
    def x(self, k, i):
        """Column of state x_{k+1} component i (k = 0..N_p-1, i = 0..2)."""
        return self.var["x"].offset + 3 * k + i

    def u(self, j, i):
        """Column of control move j component i (i = 0..3)."""
        return self.var["u"].offset + 4 * j + i

    def s(self, k):
        """Column of the wall slack of step k."""
        return self.var["s"].offset + k

    def e(self, k):
        """Column of the human-clearance slack of step k."""
        return self.var["e"].offset + k


class SparsityPattern:
    """Collects (row, col) entries in named groups and maps each entry to its slot in the CSC data
    array of the finished matrix (`finish`, then `slots`)."""

    def __init__(self, shape: tuple[int, int]):
        self.shape = shape
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.n = 0
        self._pos: np.ndarray | None = None

    def add(self, rows, cols) -> np.ndarray:
        """Entries at the broadcast (rows, cols); returns their entry ids, shaped like the broadcast."""
        r, c = np.broadcast_arrays(np.asarray(rows), np.asarray(cols))
        ids = np.arange(self.n, self.n + r.size).reshape(r.shape)
        self.rows.append(r.ravel())
        self.cols.append(c.ravel())
        self.n += r.size
        return ids

    def finish(self) -> sp.csc_matrix:
        """The CSC matrix of the pattern (data = entry id + 1, sorted indices); fixes the slot map."""
        rows = np.concatenate(self.rows)
        cols = np.concatenate(self.cols)
        m = sp.csc_matrix((np.arange(1, self.n + 1, dtype=float), (rows, cols)), shape=self.shape)
        m.sort_indices()
        if m.nnz != self.n:
            raise RuntimeError("internal error: duplicate entries in the QP sparsity pattern")
        pos = np.empty(self.n, dtype=np.int64)
        pos[m.data.astype(np.int64) - 1] = np.arange(self.n)
        self._pos = pos
        return m

    def slots(self, ids: np.ndarray) -> np.ndarray:
        """CSC data slots of entry ids (same shape)."""
        if self._pos is None:
            raise RuntimeError("internal error: SparsityPattern.slots before finish()")
        return self._pos[ids]
