"""The QP form's data of an MPC step: the data function evaluated into buffers, the back-end's
update, the answer check of a solution (``kcpmpc.control.answer``) and the plan read out of it."""
from __future__ import annotations

from typing import Optional

import casadi as ca
import numpy as np
import scipy.sparse as sp

from .answer import SAFETY_TOLERANCE, largest_violation, row_violation
from .compiled import buffered, compiled, compiling
from .qp import sparsity_matrix
from .steps import QPData

__all__ = ["QPEvaluator"]


def _csc(M) -> sp.csc_matrix:
    """A CasADi DM as a scipy CSC matrix with the same sparsity (structural zeros kept)."""
    M = ca.DM(M)
    s = M.sparsity()
    return sp.csc_matrix((np.asarray(M.nonzeros(), float), np.array(s.row()), np.array(s.colind())),
                         shape=M.shape)

class QPEvaluator:
    """The QP form's data each step: ``problem``'s data function (``MPCProblem.qp_data``; with the
    back-end's ``layout``, composed with it), compiled when ``compile`` says so
    (``kcpmpc.control.compiled``), evaluated into preallocated buffers (``theta`` is its input),
    handed to ``backend`` (``setup``, ``update``), the answer check of a solution (``violation``)
    and the plan's positions read out of it (``positions``)."""

    def __init__(self, problem, backend, compile: Optional[bool]):
        self.n_w = problem.n_w
        qp = problem.qp_data()
        self._qp = qp
        self._lo_const, self._hi_const = qp.lo.copy(), qp.hi.copy()
        # a back-end that holds the safety rows only to a tolerance (OSQP's eps_abs) gets them
        # tightened by it, so that a plan at the tolerance still keeps Delta
        tol = float(getattr(backend, "tolerance", 0.0))
        self._safe = slice(qp.n_dyn, qp.n_dyn + qp.n_safe)
        self._lo_const[self._safe] += tol
        # the answer check (``kcpmpc.control.answer``): the rows before the back-end's tightening,
        # the back-end's bound on its other rows, and its relative tolerance (OSQP's eps_rel)
        self._lo_rows, self._hi_rows = qp.lo.copy(), qp.hi.copy()
        self._abs_tol = tol
        self._rel_tol = float(getattr(backend, "relative_tolerance", 0.0))
        self._A0 = sparsity_matrix(qp.data.sparsity_out("A"))
        self._P0 = sparsity_matrix(qp.data.sparsity_out("P"), diagonal=True)
        if not qp.p_varies:  # the constant Hessian's numbers, once
            self._P0.data[:] = np.asarray(qp.data(np.zeros(problem.n_theta))[3].nonzeros(), float)
        data, codegen = qp.data, qp.codegen
        layout = getattr(backend, "layout", None)
        if layout is not None:  # the back-end's own arrays computed with the data
            lay = layout(qp.data.sparsity_out("P"), qp.data.sparsity_out("A"),
                         self._lo_const.copy(), self._hi_const.copy())
            for i in range(lay.n_out()):
                if not lay.sparsity_out(i).is_dense():
                    raise ValueError(f"a QP back-end's layout output {lay.name_out(i)!r} must be dense")
            data, codegen = qp.composed(lay)
        fn = data
        if compiling(compile, nlp=False):
            fn = compiled(data.name(), [codegen], lambda path: ca.external(data.name(), path), data,
                           wait=compile is not None, level="-O3")
        self._qp_args, self._qp_outs, self._qp_eval, self._qp_buf = buffered(fn)
        # the layout's outputs as CasADi's (column-major) matrices, views of the output buffers;
        # the general rows (output 2, read by the answer check) a matrix of any number of columns
        # (none: every row a simple bound; one), the other outputs of one column vectors
        self._layout_views = None if layout is None else [
            o.reshape(fn.size2_out(i), fn.size1_out(i)).T if fn.size2_out(i) != 1 or i == 2 else o
            for i, o in enumerate(self._qp_outs[:-2])]
        if self._layout_views is not None and not qp.p_varies:
            self._layout_views[0] = None  # a constant Hessian: the back-end keeps setup's
        # A with the data function's output buffer as its numbers (no copy per step)
        self._A_now = self._A0.copy()
        if layout is None:
            self._A_now.data = self._qp_outs[1]
        # the positions' affine map G w + g (``_result``) as a row-major view of its output
        self._G_rows = self._qp_outs[-2].reshape(self.n_w, -1).T
        if self._layout_views is not None:  # the answer check's [w; A_general w] and bounds
            self._A_general = self._layout_views[2].T
            self._checked_rows = np.empty(self.n_w + self._A_general.shape[0])
        self.evaluate = self._qp_eval   # the data at ``theta``, into the output buffers

    @property
    def theta(self) -> np.ndarray:
        """The data function's input buffer: the step's parameters are written here."""
        return self._qp_args[0]

    @property
    def safety_rows(self) -> slice:
        """The QP's safety rows (``read_out``'s row order)."""
        return self._safe

    def setup(self, backend) -> None:
        """The back-end set up anew with the QP's sparsity and constant bounds."""
        backend.setup(self._P0, np.zeros(self.n_w), self._A0, self._lo_const, self._hi_const)

    def update(self, backend) -> None:
        """The evaluated data handed to the back-end (its layout's arrays, or q, l, u and the
        nonzeros of P and A)."""
        if self._layout_views is not None:
            backend.update_layout(*self._layout_views)
        else:
            q, Ax, minus_g0, Px = self._qp_outs[:4]
            lo, hi = self._lo_const + minus_g0, self._hi_const + minus_g0
            if self._rel_tol:  # the stopping bound's relative part on the safety rows
                lo[self._safe] += self._rel_tol * self._row_scale(lo, hi)
            backend.update(q=q, l=lo, u=hi, Px=Px if self._qp.p_varies else None, Ax=Ax)

    def positions(self, w: np.ndarray, out: np.ndarray) -> None:
        """The plan's positions at steps 1..N (flat, into ``out``) from the solution w: the affine
        map that came with the evaluated data."""
        np.dot(self._G_rows, w, out=out)
        out += self._qp_outs[-1]

    def read_out(self, theta: np.ndarray) -> QPData:
        """The QP at parameters ``theta`` as scipy matrices (``QPData``), after the back-end's
        tightening of the safety rows."""
        q, A, minus_g0, P = self._qp.data(theta)[:4]
        minus_g0 = np.asarray(minus_g0).ravel()
        return QPData(_csc(P), np.asarray(q).ravel(), _csc(A), self._lo_const + minus_g0,
                      self._hi_const + minus_g0)

    def _row_scale(self, lo, hi) -> float:
        """The largest finite row bound: the scale of OSQP's relative tolerance (at a solution
        the active rows' Ax equal their bounds)."""
        b = np.concatenate([lo, hi])
        b = np.abs(b[np.isfinite(b)])
        return float(b.max(initial=1.0))

    def violation(self, w: np.ndarray) -> float:
        """How far the answer w violates this step's rows beyond their tolerances
        (``kcpmpc.control.answer``; 0: acceptable)."""
        if self._layout_views is not None:  # the back-end's own arrays: bounds, general rows
            rows, n = self._checked_rows, self.n_w   # [w; A_general w] against [blower; bupper]
            rows[:n] = w
            np.dot(self._A_general, w, out=rows[n:])
            worst = largest_violation(rows, self._layout_views[4], self._layout_views[3])
            return max(worst - SAFETY_TOLERANCE - self._abs_tol, 0.0)
        minus_g0 = self._qp_outs[2]
        lo, hi = self._lo_rows + minus_g0, self._hi_rows + minus_g0
        v = row_violation(self._A_now @ w, lo, hi)
        safe = v[self._safe].max(initial=0.0) - SAFETY_TOLERANCE
        bound = self._abs_tol + self._rel_tol * self._row_scale(lo, hi)
        v[self._safe] = 0.0
        return float(max(safe, v.max(initial=0.0) - SAFETY_TOLERANCE - bound, 0.0))
