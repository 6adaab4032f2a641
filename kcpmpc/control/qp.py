"""QP back-ends of the MPC: one status vocabulary, OSQP, DAQP and PIQP, and a registry of names.

Every back-end solves min 1/2 x'Px + q'x s.t. l <= Ax <= u (OSQP's form: P the upper triangle,
both matrices scipy CSC) with the ``kcpmpc.core.protocols.QPBackend`` calls: ``setup`` once with the
sparsity, ``update`` of the numbers every step (the nonzeros in the order of the setup's
patterns), ``warm_start`` and ``solve`` returning a ``QPResult``. A user's solver is anything with
those calls: pass the object or its class as ``MPCSettings(solver=...)``, or register it under a
name with ``register_qp_solver`` (the name is what ``kcpmpc run --qp-solver`` accepts).

* ``osqp``: ADMM (Stellato et al. 2020) on the sparse problem, to a tolerance eps_abs +
  eps_rel * max(||Ax||, ||z||); the MPC tightens its safety rows by it (``tolerance``,
  ``relative_tolerance``). Its time limit status maps to ``fallback_max_iter``.
* ``daqp``: the dual active-set solver of Arnstrom et al. 2022 on the dense condensed problem:
  an exact solution (to 1e-6 in the constraints, well below the 1 mm of Delta's eps), so no
  tightening. Rows with a single nonzero are passed as simple bounds. Its ``layout`` lets the
  MPC compute DAQP's dense arrays inside the (compiled) data function.
* ``piqp``: the proximal interior-point solver of Schwan et al. 2023 (sparse): structure
  exploiting, its iteration count does not depend on the active set.
"""
from __future__ import annotations

from typing import Any, Callable, Optional, Union

import casadi as ca
import numpy as np
import scipy.sparse as sp

from ..core import QPBackend, QPResult, Registry, Status, callable_factory

__all__ = ["Status", "QPResult", "OSQPBackend", "DAQPBackend", "PIQPBackend",
           "register_qp_solver", "unregister_qp_solver", "qp_solver_names", "make_qp_solver", "reference_solution",
           "sparsity_matrix"]

_INF = 1e30  # bounds beyond this are infinite for DAQP and PIQP


_SOLVED = frozenset(s for s in Status if s.ok)


def _checked(status: Status, iterations: int, x, y) -> QPResult:
    """A result whose solution is finite, else ``FALLBACK_NUMERICAL``."""
    x = np.asarray(x, dtype=float)
    if status in _SOLVED and not np.logical_and.reduce(np.isfinite(x)):   # ``all()`` without its wrapper
        status = Status.FALLBACK_NUMERICAL
    return QPResult(status, int(iterations), x, np.asarray(y, dtype=float))


# -- OSQP -----------------------------------------------------------------------------------------
_OSQP_STATUS = {"OSQP_SOLVED": Status.SOLVED, "OSQP_SOLVED_INACCURATE": Status.SOLVED_INACCURATE,
                "OSQP_MAX_ITER_REACHED": Status.FALLBACK_MAX_ITER,
                "OSQP_TIME_LIMIT_REACHED": Status.FALLBACK_MAX_ITER,
                "OSQP_PRIMAL_INFEASIBLE": Status.FALLBACK_INFEASIBLE,
                "OSQP_PRIMAL_INFEASIBLE_INACCURATE": Status.FALLBACK_INFEASIBLE,
                "OSQP_DUAL_INFEASIBLE": Status.FALLBACK_INFEASIBLE,
                "OSQP_DUAL_INFEASIBLE_INACCURATE": Status.FALLBACK_INFEASIBLE}


class OSQPBackend:
    """OSQP with the MPC's measured settings; ``options`` override them (OSQP's names).

    eps_abs 1e-3, eps_rel 1e-4: OSQP's default eps_rel 1e-3 scales with the lifted states (up to
    ~10) and let a plan cut Delta by a millimetre (a 0.8 mm overlap head-on at Delta = 1 mm); 1e-4
    on both took a quarter more iterations. scaling=4: OSQP re-equilibrates on every matrix
    update, which costs (3x the update at scaling=10), but without it the iteration count has a
    heavy tail (p95 of the step 10 ms against 1.3 ms on dynamic_sequence); 4 was the best median
    and tail measured.

    ``direct``: the per-step calls go to OSQP's compiled solver object behind its Python
    interface (the interface's bookkeeping around ``update`` and ``solve``, constants looked up
    and a results namespace built, cost about a tenth of the whole step); ``False`` goes through
    the public interface (same numbers).
    """

    formulation = "sparse"

    def __init__(self, direct: bool = True, **options):
        self.options = dict(eps_abs=1e-3, eps_rel=1e-4, max_iter=4000, check_termination=5,
                            scaling=4, polishing=False, warm_starting=True, verbose=False,
                            adaptive_rho=True)
        self.options.update(options)
        self.direct = bool(direct)
        # the safety rows hold to OSQP's stopping bound eps_abs + eps_rel * max(||Ax||, ||z||):
        # the MPC tightens them by it (``kcpmpc.control.answer``)
        self.tolerance = float(self.options["eps_abs"])
        self.relative_tolerance = float(self.options["eps_rel"])

    def setup(self, P: sp.csc_matrix, q: np.ndarray, A: sp.csc_matrix, l: np.ndarray,
              u: np.ndarray) -> None:
        import osqp
        self._solver = osqp.OSQP()
        self._inf = float(self._solver.constant("OSQP_INFTY"))
        self._status = {int(getattr(osqp.SolverStatus, k)): v for k, v in _OSQP_STATUS.items()
                        if hasattr(osqp.SolverStatus, k)}
        self._solver.setup(P=P, q=q, A=A, l=self._clip(l), u=self._clip(u), **self.options)
        # OSQP's compiled solver object is the private attribute ``_solver`` of its Python
        # interface: osqp 1.x has no public route to it. Without it (or its calls), the public
        # interface; tests/test_qp_backends.py fails when osqp changes it.
        ext = getattr(self._solver, "_solver", None) if self.direct else None
        needed = ("update_data_vec", "update_data_mat", "warm_start", "solve", "solution", "info")
        self._ext = ext if ext is not None and all(hasattr(ext, a) for a in needed) else None

    @property
    def uses_compiled_solver(self) -> bool:
        """True when the per-step calls go to OSQP's compiled solver object (``direct`` and an
        osqp that has it), False when they go through the public interface."""
        return self._ext is not None

    def _clip(self, v):
        return None if v is None else np.clip(v, -self._inf, self._inf)

    def update(self, q=None, l=None, u=None, Px=None, Ax=None) -> None:
        if self._ext is not None:
            self._ext.update_data_vec(q=q, l=self._clip(l), u=self._clip(u))
            if Px is not None or Ax is not None:
                self._ext.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)
            return
        data = {k: v for k, v in dict(q=q, l=l, u=u, Px=Px, Ax=Ax).items() if v is not None}
        self._solver.update(**data)

    def limit(self, iterations: int, seconds: float) -> None:
        """The next solves' caps (a step's deadline): OSQP's ``max_iter`` and ``time_limit``."""
        self._solver.update_settings(max_iter=int(iterations), time_limit=float(seconds))

    def warm_start(self, x=None, y=None) -> None:
        if self._ext is not None:
            self._ext.warm_start(x, y)
        else:
            self._solver.warm_start(x=x, y=y)

    def solve(self) -> QPResult:
        if self._ext is not None:
            self._ext.solve()
            info, x, y = self._ext.info, self._ext.solution.x, self._ext.solution.y
        else:
            res = self._solver.solve(raise_error=False)
            info, x, y = res.info, res.x, res.y
        status = self._status.get(int(info.status_val), Status.FALLBACK_NUMERICAL)
        return _checked(status, info.iter, x, y)


# -- the row structure shared by DAQP and PIQP ----------------------------------------------------
class _Rows:
    """Rows of A split once by structure: single-nonzero rows become simple bounds on their
    variable (at most one per variable), rows with l == u at setup equalities, the rest general
    inequalities. ``bounds(Ax, l, u)`` maps the row bounds of a step to variable bounds."""

    def __init__(self, A: sp.csc_matrix, l, u):
        A = sp.csc_matrix(A)
        n, m = A.shape[1], A.shape[0]
        rows = A.indices
        counts = np.bincount(rows, minlength=m)
        cols = np.repeat(np.arange(n), np.diff(A.indptr))
        single = counts[rows] == 1
        first = np.unique(cols[single], return_index=True)[1]
        b_nz = np.flatnonzero(single)[first]        # nonzero index of each bound's entry
        self.n, self.m = n, m
        self.bound_nz, self.bound_rows, self.bound_cols = b_nz, rows[b_nz], cols[b_nz]
        general = np.setdiff1d(np.arange(m), self.bound_rows)
        l, u = np.asarray(l, float), np.asarray(u, float)
        eq = l[general] == u[general]
        self.eq_rows, self.in_rows = general[eq], general[~eq]
        self.general_rows = np.concatenate([self.eq_rows, self.in_rows])
        # each row's dual in the solvers' order [variable bounds (n); general rows]
        self.dual_at = np.empty(m, dtype=np.int64)
        self.dual_at[self.bound_rows] = self.bound_cols
        self.dual_at[self.general_rows] = n + np.arange(len(self.general_rows))
        self.A = A

    def bounds(self, a, l, u, xl, xu, where=np.where) -> None:
        """Fill the variable bounds xl, xu (n,) from A's entries of the bound rows ``a``
        (``Ax[bound_nz]``) and the rows' bounds l, u: l / a and u / a, swapped where a < 0. The
        same code for numpy arrays and, with ``where=casadi.if_else``, CasADi expressions (a
        back-end's ``layout``); xl, xu keep their values (infinite) where no row bounds a variable."""
        lo, hi = l[self.bound_rows] / a, u[self.bound_rows] / a
        neg = a < 0
        xl[self.bound_cols] = where(neg, hi, lo)
        xu[self.bound_cols] = where(neg, lo, hi)

    def dual_scale(self, a, scale):
        """The factor from a dual in the solvers' order to the row's, written into ``scale``
        (ones, m; numpy or CasADi) and returned: 1 / A's entry ``a`` (``Ax[bound_nz]``) for a bound
        row, 1 for a general row."""
        scale[self.bound_rows] = 1.0 / a
        return scale

    def row_duals(self, lam, scale) -> np.ndarray:
        """Duals of A's rows (OSQP's layout) from duals in the solvers' order [variable bounds
        (n); general rows in ``general_rows`` order] and ``dual_scale``."""
        return lam[self.dual_at] * scale


def sparsity_matrix(sparsity: ca.Sparsity, diagonal: bool = False) -> sp.csc_matrix:
    """A scipy CSC matrix with a CasADi sparsity and placeholder values: ones, or with
    ``diagonal`` 1 on the diagonal and 1e-3 elsewhere (a positive definite stand-in for a
    Hessian's pattern). Its nonzeros are in CasADi's order (both store column-compressed with
    sorted rows; checked), so ``update``s of the nonzeros line up; OSQP keeps every structural
    entry."""
    rows, cols = sparsity.get_triplet()
    values = np.where(np.array(rows) == np.array(cols), 1.0, 1e-3) if diagonal else np.ones(len(rows))
    M = sp.csc_matrix((values, (rows, cols)), shape=sparsity.shape)
    if not (np.array_equal(M.indices, sparsity.row()) and np.array_equal(M.indptr, sparsity.colind())):
        raise RuntimeError("sparsity order of CasADi and scipy differ")
    return M


def _keep(backend, **arrays) -> None:
    """Copy the given (not None) arrays into the back-end's stored ``_name`` arrays."""
    for name, value in arrays.items():
        if value is not None:
            getattr(backend, f"_{name}")[:] = value


def _nz_positions(M: sp.csc_matrix, rows, shape):
    """Flat indices of a CSC matrix's nonzeros (in storage order) selected to ``rows``'s order
    in a dense row-major array of ``shape``."""
    cols = np.repeat(np.arange(M.shape[1]), np.diff(M.indptr))
    remap = np.full(M.shape[0], -1)
    remap[rows] = np.arange(len(rows))
    r = remap[M.indices]
    keep = r >= 0
    return np.flatnonzero(keep), r[keep] * shape[1] + cols[keep]


# -- DAQP -----------------------------------------------------------------------------------------
_DAQP_STATUS = {1: Status.SOLVED, 2: Status.SOLVED_INACCURATE, -1: Status.FALLBACK_INFEASIBLE,
                -4: Status.FALLBACK_MAX_ITER}
#: DAQP's constraint state (its ``sense``) of a row whose dual is < 0, 0, > 0: active at the
#: lower bound (ACTIVE + LOWER), inactive, active at the upper bound (ACTIVE)
_DAQP_SENSE = np.array([3, 0, 1], dtype=np.intc)
_DAQP_PRIMAL_TOL = 1e-6   # DAQP's default primal tolerance
#: DAQP's update work (general rows x variables^2, the product M = A R^-1) from which
#: ``DAQPBackend`` screens by default: measured in closed loop on dynamic_sequence, the screen
#: cost more than it saved at 90 rows x 31 variables (N = 10, one slack per step) and cut the
#: update and the solve by a quarter at 270 x 91 (N = 30); at 80 x 22 (N = 10, two slacks) it cut
#: a step's instructions by 9% but its update part measured slower in wall time
SCREEN_WORK = 4e5


class _Screen:
    """Which general rows of A a step's box of simple bounds makes redundant (a presolve's
    activity bounds: Brearley, Mitra and Williams 1975; Andersen and Andersen 1995, sec. 3).

    Over the box xl <= x <= xu, row a'x takes values in [sum_j min(a_j xl_j, a_j xu_j),
    sum_j max(a_j xl_j, a_j xu_j)]. A row whose range over the box widened by the solver's
    primal tolerance tol (a solution may leave the box by that much) lies inside its bounds
    tightened by tol holds at every point of the box: leaving it out changes neither the feasible
    set nor, the cost being strictly convex, the solution. Infinite variable bounds are taken
    as +-1e20 (a row that needs one is never redundant); a row's side whose bound is infinite
    (known from the constant bounds at setup) is not computed. ``keep`` is written once for numpy
    and CasADi (``fmin``, ``fmax`` and ``dot``, a constant sparse matrix times a vector)."""

    BIG = 1e20

    def __init__(self, A: sp.csc_matrix, general: np.ndarray, lower: np.ndarray, upper: np.ndarray):
        G = sp.csr_matrix(sp.csc_matrix((np.arange(1, A.nnz + 1, dtype=float), A.indices, A.indptr),
                                        A.shape)[general])
        G.sort_indices()
        #: per side (lower, upper): the nonzeros (A's storage order) of the rows with a finite
        #: bound on it, their columns, the row sums (rows x nonzeros) and the rows' places
        #: among the general rows (general rows x rows)
        self.sides = []
        for finite in (np.isfinite(lower), np.isfinite(upper)):
            rows = np.flatnonzero(finite)
            sub = G[rows]
            at = np.repeat(np.arange(len(rows)), np.diff(sub.indptr))
            total = sp.csr_matrix((np.ones(len(at)), (at, np.arange(len(at)))), shape=(len(rows), len(at)))
            place = sp.csr_matrix((np.ones(len(rows)), (rows, np.arange(len(rows)))),
                                  shape=(len(general), len(rows)))
            self.sides.append((sub.data.astype(np.int64) - 1, sub.indices.astype(np.int64), total, place,
                               rows))

    def keep(self, a_lower, a_upper, xl, xu, lower, upper, tol: float, fmin=np.fmin, fmax=np.fmax,
             dot=lambda M, v: M @ v):
        """1 where a general row may be active (kept), 0 where it is redundant, from the entries
        ``a_lower`` (``Ax[sides[0][0]]``) and ``a_upper`` of the rows with a finite lower and
        upper bound, the variable bounds xl, xu, and those rows' bounds ``lower`` and ``upper``."""
        xl, xu = fmax(xl - tol, -self.BIG), fmin(xu + tol, self.BIG)
        (nz_l, cols_l, total_l, place_l, _), (nz_u, cols_u, total_u, place_u, _) = self.sides
        low = dot(total_l, fmin(a_lower * xl[cols_l], a_lower * xu[cols_l]))
        high = dot(total_u, fmax(a_upper * xl[cols_u], a_upper * xu[cols_u]))
        return fmax(dot(place_l, 1.0 - (low >= lower + tol)), dot(place_u, 1.0 - (high <= upper - tol)))


class _DAQPModel:
    """A ``daqp.Model`` for a fixed number of general rows and the version of the Hessian it holds."""

    defaults: Optional[dict] = None   # DAQP's default settings, read from the first model

    def __init__(self, settings: dict):
        self.model: Any = None
        self.settings = dict(settings)
        self.h_version = -1

    def configure(self, settings: dict) -> None:
        """DAQP's defaults with ``settings`` over them (set when the model is set up)."""
        self.settings = {**(type(self).defaults or {}), **settings}
        if self.model is not None:
            self.model.settings = self.settings

    def load(self, H, f, A, bupper, blower, sense, h_version: int) -> None:
        """Set the model up (the first time) or update it."""
        if self.model is None:
            import daqp
            self.model = daqp.Model()
            exitflag, _ = self.model.setup(H, f, A, bupper, blower, sense)
            if exitflag < 0:
                raise RuntimeError(f"DAQP setup failed (exit flag {exitflag})")
            if type(self).defaults is None:
                type(self).defaults = dict(self.model.settings)
            self.configure(self.settings)
        else:   # (no general rows: no A to give, daqp 0.11's update reads past an empty one)
            self.model.update(H=H if self.h_version != h_version else None, f=f,
                              A=A if A.shape[0] else None, bupper=bupper, blower=blower, sense=sense)
        self.h_version = h_version


class DAQPBackend:
    """DAQP (``daqp.Model``) on dense data: the Hessian P + P' - diag(P), the rows of A with two
    or more nonzeros, single-nonzero rows as simple bounds, l == u rows as equalities. Each step
    it starts from the previous step's working set (``warm_start`` with duals sets it instead).

    ``screen``: every step, the general rows that the simple bounds make
    redundant (``_Screen``: an obstacle's or the workspace's half-space that no input sequence
    within the bounds brings the plan near) are left out of the problem DAQP is given, so its
    update (M = A R^-1, a product over every row) and its solve work on the others only; the
    solution is the same. DAQP's problem dimensions are fixed at its setup, so one
    ``daqp.Model`` is kept per number of rows given, and the working set is carried from one to
    the next (by the rows' ``sense``: active at the lower or upper bound). The screen's own
    work (the rows' ranges in the data function, the rows' copies in Python) pays off on large
    problems only: ``screen`` None (the default) screens when rows * n^2 >= ``SCREEN_WORK``;
    True or False always or never.
    ``options`` are DAQP settings (``primal_tol``, ``iter_limit``, ...)."""

    formulation = "condensed"
    tolerance = 0.0
    uses_warm_start = False  # it keeps its own working set (``warm_start``)

    def __init__(self, screen: Optional[bool] = None, **options):
        self.screen = None if screen is None else bool(screen)
        self.options = dict(options)

    def screens(self, n: int, rows: int) -> bool:
        """Whether a problem of ``n`` variables and ``rows`` general rows is screened: as
        ``screen`` says, or (None) when DAQP's update work rows * n^2 is at least
        ``SCREEN_WORK``."""
        return self.screen if self.screen is not None else rows * n * n >= SCREEN_WORK

    def setup(self, P: sp.csc_matrix, q, A: sp.csc_matrix, l, u) -> None:
        P = sp.csc_matrix(P)
        n = P.shape[0]
        self._rows = rows = _Rows(A, l, u)
        self._general = general = rows.general_rows
        pcols = np.repeat(np.arange(n), np.diff(P.indptr))
        self._p_upper = P.indices * n + pcols
        self._p_lower = pcols * n + P.indices
        self._a_sel, self._a_flat = _nz_positions(rows.A, general, (len(general), n))
        self._screen = _Screen(rows.A, general, np.asarray(l, float)[general], np.asarray(u, float)[general])
        self._tol = float(self.options.get("primal_tol", _DAQP_PRIMAL_TOL))
        self._H = np.zeros((n, n))
        self._Ad = np.zeros((len(general), n))
        self._bu = np.full(n + len(general), np.inf)
        self._bl = np.full(n + len(general), -np.inf)
        # the rows' states: equalities ACTIVE + IMMUTABLE for good, the rest from the last solve
        self._sense_eq = np.zeros(n + len(general), dtype=np.intc)
        self._sense_eq[n:n + len(rows.eq_rows)] = 5
        self._Ax = np.array(rows.A.data, dtype=float)
        self._l, self._u, self._q = np.array(l, float), np.array(u, float), np.array(q, float)
        self._lam = np.zeros(n + len(general))   # the last solve's duals, every row (DAQP's order)
        self._at = np.arange(n + len(general))   # the rows given, DAQP's order (all without screen)
        self._kept = np.arange(len(general))     # the general rows given
        signature = (n, general.tobytes(), rows.eq_rows.tobytes())
        if getattr(self, "_signature", None) != signature:   # the models of the last setup fit
            self._models: dict = {}   # number of general rows given -> _DAQPModel
            self._signature = signature
        self._settings = dict(self.options)
        for entry in self._models.values():
            entry.configure(self._settings)
        self._h_version = getattr(self, "_h_version", 0) + 1
        self._entry: Optional[_DAQPModel] = None   # the model of the last update
        self._given: Optional[bytes] = None   # the rows given to it (the keep mask's bytes)
        self._set_H(P.data)
        self._fill(self._l, self._u)
        self._dual_scale = rows.dual_scale(self._Ax[rows.bound_nz], np.ones(rows.m))
        self._load(self._H, self._q, self._Ad, self._bu, self._bl, self._keep())

    def _set_H(self, Px):
        H = self._H.ravel()
        H[self._p_lower] = Px
        H[self._p_upper] = Px
        self._h_version += 1

    def _fill(self, l, u):
        rows, n = self._rows, self._rows.n
        Ad = self._Ad.ravel()
        Ad[self._a_flat] = self._Ax[self._a_sel]
        rows.bounds(self._Ax[rows.bound_nz], l, u, self._bl[:n], self._bu[:n])  # DAQP: +-inf, no bound
        self._bl[n:] = l[self._general]
        self._bu[n:] = u[self._general]

    def _keep(self) -> Optional[np.ndarray]:
        """``_Screen.keep`` of the stored arrays (None without ``screen``)."""
        if not self.screens(self._rows.n, len(self._general)):
            return None
        n, (low, high) = self._rows.n, self._screen.sides
        return self._screen.keep(self._Ax[low[0]], self._Ax[high[0]], self._bl[:n], self._bu[:n],
                                 self._bl[n:][low[4]], self._bu[n:][high[4]], self._tol)

    def update(self, q=None, l=None, u=None, Px=None, Ax=None) -> None:
        if Px is not None:
            self._set_H(Px)
        _keep(self, q=q, l=l, u=u, Ax=Ax)
        if l is not None or u is not None or Ax is not None:
            self._fill(self._l, self._u)
        if Ax is not None:
            self._dual_scale = self._rows.dual_scale(self._Ax[self._rows.bound_nz], np.ones(self._rows.m))
        self._load(self._H, self._q, self._Ad, self._bu, self._bl, self._keep())

    def _load(self, H, f, A, bupper, blower, keep) -> None:
        """Give DAQP the problem with the general rows ``keep`` marks (None: every row): to the
        model for that many rows, with H when it has not seen the current one, and with the
        working set of the last solve whenever the rows it is given differ from the ones it
        solved last (DAQP keeps its own otherwise)."""
        if keep is None:
            given, count = b"", len(self._general)
        else:
            given = keep.tobytes()
            if given != self._given:
                self._kept = np.flatnonzero(keep)
                self._at = np.concatenate((self._at[:self._rows.n], self._kept + self._rows.n))
            A, bupper, blower = A[self._kept], bupper[self._at], blower[self._at]
            count = len(self._kept)
        entry: _DAQPModel = self._models.get(count) or self._models.setdefault(count, _DAQPModel(self._settings))
        sense = None
        if entry is not self._entry or given != self._given:   # the working set by row
            lam = self._lam[self._at]
            sense = self._sense_eq[self._at] | _DAQP_SENSE[np.sign(lam).astype(np.intp) + 1]
        entry.load(H, f, A, bupper, blower, sense, self._h_version)
        self._entry, self._given, self._model = entry, given, entry.model

    @property
    def left_out(self) -> np.ndarray:
        """The rows of A (setup's numbering) that the last update left out as redundant."""
        out = np.ones(len(self._general), dtype=bool)
        out[self._kept] = False
        return self._general[out]

    def limit(self, iterations: int, seconds: float) -> None:
        """The next solves' cap (a step's deadline): DAQP's ``iter_limit`` (its ``time_limit``
        has no effect in daqp 0.11)."""
        self._settings["iter_limit"] = int(iterations)
        for entry in self._models.values():
            entry.configure({"iter_limit": int(iterations)})

    def warm_start(self, x=None, y=None) -> None:
        """Nothing: DAQP starts from the previous solve's working set, which measured best in
        closed loop (dynamic_sequence: 2 iterations median, 3 from the active set of the
        previous duals, 16 cold)."""

    def layout(self, P: ca.Sparsity, A: ca.Sparsity, l, u) -> ca.Function:
        """The step's data in DAQP's own arrays, as a CasADi function of the MPC's data (q, A,
        minus_g0 and P for the patterns ``P`` and ``A``, the rows' bounds l + minus_g0 and
        u + minus_g0): H dense, f, the general rows of A (n x rows: DAQP's row-major), the upper
        and lower bounds, the duals' scale (``_Rows.dual_scale``) and which general rows may be
        active (``_Screen.keep``; ones without ``screen``). The MPC composes it with its data
        function (``kcpmpc.core.protocols.QPBackend``), so that ``update_layout`` hands DAQP
        the function's output buffers with no copy or index in Python."""
        pattern = sparsity_matrix(A)
        rows = _Rows(pattern, l, u)
        n, general = P.size1(), rows.general_rows.tolist()
        q, Ax = ca.MX.sym("q", n), ca.MX.sym("A", A)
        minus_g0, Px = ca.MX.sym("minus_g0", A.size1()), ca.MX.sym("P", P)
        H = ca.densify(Px + Px.T - ca.diag(ca.diag(Px)))
        lrow, urow = ca.DM(np.asarray(l, float)) + minus_g0, ca.DM(np.asarray(u, float)) + minus_g0
        a = Ax.nz[rows.bound_nz.tolist()]
        xl, xu = ca.MX(ca.DM.ones(n) * -np.inf), ca.MX(ca.DM.ones(n) * np.inf)
        rows.bounds(a, lrow, urow, xl, xu, where=ca.if_else)
        scale = rows.dual_scale(a, ca.MX(ca.DM.ones(A.size1())))
        if self.screens(n, len(general)):
            screen = _Screen(rows.A, rows.general_rows, np.asarray(l, float)[general],
                             np.asarray(u, float)[general])
            (nz_l, *_, rows_l), (nz_u, *_, rows_u) = screen.sides
            keep = screen.keep(Ax.nz[nz_l.tolist()], Ax.nz[nz_u.tolist()], xl, xu,
                               lrow[general][rows_l.tolist()], urow[general][rows_u.tolist()],
                               float(self.options.get("primal_tol", _DAQP_PRIMAL_TOL)),
                               fmin=ca.fmin, fmax=ca.fmax, dot=lambda M, v: ca.mtimes(ca.DM(M), v))
        else:
            keep = ca.MX.ones(len(general))
        return ca.Function("daqp_layout", [q, Ax, minus_g0, Px],
                           [H, q, ca.densify(Ax.T[:, general]), ca.vertcat(xu, urow[general]),
                            ca.vertcat(xl, lrow[general]), scale, ca.densify(keep)],
                           ["q", "A", "minus_g0", "P"],
                           ["H", "f", "A_t", "bupper", "blower", "dual_scale", "keep"])

    def update_layout(self, H, f, A_t, bupper, blower, dual_scale, keep) -> None:
        """``update`` from ``layout``'s outputs (CasADi's column-major matrices); H None: the
        Hessian is constant, and DAQP keeps its factorisation (daqp's ``update`` refactorises
        only when given H: the update mask without ``UPDATE_Rinv``)."""
        self._dual_scale = dual_scale
        if H is not None:
            self._h_version += 1
        self._load(self._H if H is None else H.T, f, A_t.T, bupper, blower,
                   keep if self.screens(self._rows.n, len(self._general)) else None)

    def solve(self) -> QPResult:
        x, _, exitflag, info = self._model.solve()
        if self._given:   # some general rows left out: their duals are 0
            lam = self._lam
            lam[:] = 0.0
            lam[self._at] = info["lam"]
        else:   # every row given: DAQP's duals (a fresh array) in its order
            lam = self._lam = info["lam"]
        y = self._rows.row_duals(lam, self._dual_scale)
        return _checked(_DAQP_STATUS.get(exitflag, Status.FALLBACK_NUMERICAL), info["iterations"], x, y)


# -- PIQP -----------------------------------------------------------------------------------------
class PIQPBackend:
    """PIQP's sparse solver: l == u rows as equalities, single-nonzero rows as variable bounds,
    the rest as two-sided inequalities. ``options`` are PIQP settings (``eps_abs``, ...); the
    default tolerance 1e-6 is reported as ``tolerance`` (the MPC tightens by it)."""

    formulation = "sparse"

    def __init__(self, **options):
        self.options = dict(eps_abs=1e-6, eps_rel=1e-7)
        self.options.update(options)
        self.tolerance = float(self.options["eps_abs"])

    def setup(self, P: sp.csc_matrix, q, A: sp.csc_matrix, l, u) -> None:
        import piqp
        self._piqp = piqp
        self._rows = rows = _Rows(A, l, u)
        self._P = sp.csc_matrix(P, copy=True)
        self._Ax = np.array(rows.A.data, dtype=float)
        self._l, self._u = np.array(l, float), np.array(u, float)
        self._q = np.array(q, float)
        A = rows.A
        self._Aeq = sp.csc_matrix(A[rows.eq_rows])
        self._G = sp.csc_matrix(A[rows.in_rows])
        # positions of A's nonzeros in the row blocks, for updates
        self._eq_sel, self._eq_pos = self._block_map(A, rows.eq_rows, self._Aeq)
        self._in_sel, self._in_pos = self._block_map(A, rows.in_rows, self._G)
        self._solver = piqp.SparseSolver()
        for k, v in self.options.items():
            setattr(self._solver.settings, k, v)
        self._solver.setup(self._P, self._q, *self._data())

    @staticmethod
    def _block_map(A, rows, block):
        """Which of A's nonzeros (storage order) land where in ``block`` = A[rows] (CSC)."""
        marker = sp.csc_matrix((np.arange(1, A.nnz + 1, dtype=float), A.indices, A.indptr), A.shape)
        sub = sp.csc_matrix(marker[rows])
        sub.sort_indices()
        block.sort_indices()
        return sub.data.astype(int) - 1, np.arange(sub.nnz)

    def _data(self):
        rows = self._rows
        self._Aeq.data[self._eq_pos] = self._Ax[self._eq_sel]
        self._G.data[self._in_pos] = self._Ax[self._in_sel]
        xl, xu = np.full(rows.n, -_INF), np.full(rows.n, _INF)
        rows.bounds(self._Ax[rows.bound_nz], np.clip(self._l, -_INF, _INF), np.clip(self._u, -_INF, _INF),
                    xl, xu)
        b = self._l[rows.eq_rows]
        hl = np.clip(self._l[rows.in_rows], -_INF, _INF)
        hu = np.clip(self._u[rows.in_rows], -_INF, _INF)
        return self._Aeq, b, self._G, hl, hu, xl, xu

    def update(self, q=None, l=None, u=None, Px=None, Ax=None) -> None:
        _keep(self, q=q, l=l, u=u, Ax=Ax)
        if Px is not None:
            self._P.data[:] = Px
        Aeq, b, G, hl, hu, xl, xu = self._data()
        self._solver.update(P=self._P if Px is not None else None, c=self._q,
                            A=Aeq if Ax is not None else None, b=b,
                            G=G if Ax is not None else None, h_l=hl, h_u=hu, x_l=xl, x_u=xu)

    def limit(self, iterations: int, seconds: float) -> None:
        """The next solves' cap (a step's deadline): PIQP's ``max_iter``. PIQP has no time
        limit, so ``seconds`` is not used: the MPC's iteration cap is its model of the time
        (``SolveCost``: the run's solves, this back-end's whole ``solve`` call timed)."""
        self._solver.settings.max_iter = max(int(iterations), 1)

    def warm_start(self, x=None, y=None) -> None:
        """Interior-point: no warm start (PIQP starts from its own central point)."""

    def solve(self) -> QPResult:
        piqp = self._piqp
        status = self._solver.solve()
        res = self._solver.result
        mapping = {piqp.PIQP_SOLVED: Status.SOLVED, piqp.PIQP_MAX_ITER_REACHED: Status.FALLBACK_MAX_ITER,
                   piqp.PIQP_PRIMAL_INFEASIBLE: Status.FALLBACK_INFEASIBLE,
                   piqp.PIQP_DUAL_INFEASIBLE: Status.FALLBACK_INFEASIBLE}
        rows = self._rows
        lam_x = np.asarray(res.z_bu, float) - np.asarray(res.z_bl, float)
        lam_in = np.asarray(res.z_u, float) - np.asarray(res.z_l, float)
        lam_rows = np.concatenate([np.asarray(res.y, float), lam_in])
        y = rows.row_duals(np.concatenate([lam_x, lam_rows]),
                           rows.dual_scale(self._Ax[rows.bound_nz], np.ones(rows.m)))
        return _checked(mapping.get(status, Status.FALLBACK_NUMERICAL), res.info.iter, res.x, y)


# -- a reference solution -------------------------------------------------------------------------
def reference_solution(P: sp.csc_matrix, q, A: sp.csc_matrix, l, u, tol: float = 1e-12):
    """The QP solved by IPOPT (interior point, through CasADi, dense matrices) to ``tol``: a
    slow, tight reference independent of every back-end above, for tests and benchmarks.
    Returns x, or None when IPOPT does not succeed."""
    import casadi as ca
    P, A = sp.csc_matrix(P).toarray(), sp.csc_matrix(A).toarray()
    H = P + P.T - np.diag(np.diag(P))
    w = ca.SX.sym("w", len(q))
    nlp = {"x": w, "f": 0.5 * ca.dot(w, ca.mtimes(ca.DM(H), w)) + ca.dot(ca.DM(q), w),
           "g": ca.mtimes(ca.DM(A), w)}
    solver = ca.nlpsol("reference", "ipopt", nlp, {"print_time": False, "ipopt.print_level": 0,
                                                   "ipopt.sb": "yes", "ipopt.tol": tol})
    sol = solver(lbg=l, ubg=u)
    return np.asarray(sol["x"]).ravel() if solver.stats()["success"] else None


# -- the registry -----------------------------------------------------------------------------------
#: the QP back-ends by name (``kcpmpc.core.Registry``)
_SOLVERS: Registry[Callable[..., QPBackend]] = Registry(
    "QP solver", {"osqp": OSQPBackend, "daqp": DAQPBackend, "piqp": PIQPBackend},
    check=callable_factory("QP solver"))


def register_qp_solver(name: str, factory: Callable[..., QPBackend], replace: bool = False) -> None:
    """Make ``factory(**options)`` (a class or a function returning a ``QPBackend``) available
    as ``MPCSettings(solver=name)`` and ``kcpmpc run --qp-solver name``; a name taken by another
    factory needs ``replace=True``."""
    _SOLVERS.register(name, factory, replace)


def unregister_qp_solver(name: str) -> None:
    """Forget a back-end added with ``register_qp_solver`` (the built-in ones stay)."""
    users = [n for n in _SOLVERS.registered() if not _SOLVERS.is_built_in(n)]
    if name not in users:
        raise ValueError(f"{name!r} is not a registered QP solver of the user's; registered: "
                         f"{', '.join(users) or 'none'}")
    _SOLVERS.unregister(name)


def qp_solver_names():
    """The registered QP solver names, in registration order."""
    return tuple(_SOLVERS.names())


def make_qp_solver(spec: Union[str, Callable[..., QPBackend], QPBackend],
                   options: Optional[dict] = None) -> QPBackend:
    """A fresh back-end from a name, a class/factory (called with ``options``) or an object
    with the ``QPBackend`` calls (copied, so that every MPC has its own)."""
    import copy
    options = dict(options or {})
    if isinstance(spec, str):
        return _SOLVERS.get(spec)(**options)
    if isinstance(spec, type) or (callable(spec) and not hasattr(spec, "solve")):
        return spec(**options)
    if isinstance(spec, QPBackend) and all(callable(getattr(spec, a)) for a in
                                           ("setup", "update", "warm_start", "solve")):
        if options:
            raise ValueError("solver options apply to a solver given by name or class, not an object")
        return copy.deepcopy(spec)
    raise ValueError(f"solver must be a name, a class or an object with setup/update/warm_start/"
                     f"solve, got {spec!r}")
