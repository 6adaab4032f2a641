"""Linear MPC in the lifted space (paper, eq. 6 with the softened constraints 7-8).

One builder writes the problem once in CasADi:

    min  sum_k w_k ||C_p z_k - r_k||^2 + ||u_k||_R^2 + ||u_k - u_{k-1}||_Rd^2
         + S (eps_s^2 + sum_k eps_k^2) + rho (eps_s + sum_k eps_k)
    s.t. z_{k+1} = A_k z_k + B_k u_k + d_k          (the lifted model, linearised along the
                                                     previous plan: exact for a linear lift)
         h_j(C_p z_k) + eps_s + eps_k >= Delta_k     (every obstacle j and the workspace)
         u_min <= u_k <= u_max,  eps >= 0,  eps_s + eps_k <= eps_max

and the two controllers differ only in how the safety function h is written:

* ``halfspace``: h_j(p) = sd_j(pbar_k) + grad sd_j(pbar_k)' (p - pbar_k), the first-order
  expansion of the same signed distance at the previous plan's position pbar_k (shifted by one
  step). The signed distance to a convex obstacle is convex, so this half-space a'p + c
  (||a|| = 1) is a lower bound of it everywhere and tight at pbar_k: the convex feasible set of
  Liu et al. 2018, the same half-space as ``Obstacle.halfspace``. The problem is a convex QP whose
  sparse data (P, q, A, l, u) are derived from the CasADi expressions once; each step evaluates
  their numbers (half-spaces included) into preallocated buffers, hands them to OSQP with
  ``update`` and warm-starts it.
* ``nonlinear``: h_j(p) = the exact signed distance to obstacle j: an NLP solved by IPOPT through
  ``nlpsol``, built in SX and warm-started from the shifted previous solution.

The bilinear model z+ = A z + B u + sum_i u_i H_i z is linearised (by CasADi's Jacobians of the
model's step function) along the previous plan shifted by one step, rolled out from the measured
state: a time-varying linear model, still one QP per step. The slack structure (one shared slack
eps_s, one per step eps_k, quadratic plus L1 penalty, bounded) follows Zeilinger et al. 2014.
"""
from __future__ import annotations

import hashlib
import logging
import math
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import List, Optional, Sequence

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from .obstacles import Circle, ObstacleSet, Polygon, Workspace

__all__ = ["MPCSettings", "MPCStep", "MPC", "CONSTRAINT_FORMS"]

log = logging.getLogger(__name__)
CONSTRAINT_FORMS = ("halfspace", "nonlinear")
FORMULATIONS = ("condensed", "sparse")
_SLACK_ACTIVE = 2e-3  # metres: a slack above this counts as "needed" (twice the QP tolerance)


@dataclass
class MPCSettings:
    """Settings of the MPC with their defaults; checked when set (acados style).

    horizon: N steps. position_weight / terminal_weight: w_k on ||p_k - r_k||^2 (k < N, k = N).
    input_weight: diagonal R (one per input, or one number for all). rate_weight: Rd on input
    changes. slack_quadratic S, slack_linear rho (an exact penalty above the constraint
    multipliers, so slacks stay zero whenever the tightened problem is feasible), slack_max eps_max.
    constraint: ``halfspace`` (QP, OSQP) or ``nonlinear`` (NLP, IPOPT).
    formulation: ``condensed`` (the lifted states eliminated: few variables, dense small blocks)
    or ``sparse`` (states kept as variables with the dynamics as equalities: better for long
    horizons). ``None`` picks ``sparse``, measured fastest for both solvers at N = 10: its
    CasADi data function is four times cheaper to evaluate than the condensed one.
    compile: generate C code for the QP's data function and compile it with the system's C
    compiler (``$CC`` or ``cc``), cached on disk by the code's hash (``$KCPMPC_CACHE/compiled``,
    verified before it is loaded: see ``_compiled``): the first build of a problem costs a few seconds, every step is then faster. Without a
    compiler it logs a warning and keeps CasADi's virtual machine.
    osqp: extra OSQP settings; ipopt: extra IPOPT options.
    """

    horizon: int = 10
    position_weight: float = 10.0
    terminal_weight: float = 50.0
    input_weight: object = 0.05
    rate_weight: float = 0.5
    slack_quadratic: float = 1e4
    slack_linear: float = 1e3
    slack_max: float = 0.5
    constraint: str = "halfspace"
    formulation: Optional[str] = None
    compile: bool = False
    osqp: dict = field(default_factory=dict)
    ipopt: dict = field(default_factory=dict)

    def __post_init__(self):
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, (int, np.integer)) or self.horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {self.horizon!r}")
        for f in ("position_weight", "terminal_weight", "rate_weight", "slack_quadratic",
                  "slack_linear", "slack_max"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{f} must be a finite number >= 0, got {v!r}")
        w = np.atleast_1d(np.asarray(self.input_weight, dtype=float))
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError(f"input_weight must be finite and >= 0, got {self.input_weight!r}")
        if self.constraint not in CONSTRAINT_FORMS:
            raise ValueError(f"constraint must be one of {CONSTRAINT_FORMS}, got {self.constraint!r}")
        if self.formulation is None:
            self.formulation = "sparse"
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"formulation must be one of {FORMULATIONS}, got {self.formulation!r}")


@dataclass
class MPCStep:
    """What one control step returns (times in milliseconds, from ``time.perf_counter``)."""

    u: np.ndarray
    plan: np.ndarray            # predicted positions (N + 1, 2), the current one first
    inputs: np.ndarray          # planned inputs (N, n_u)
    slack_shared: float
    slacks: np.ndarray          # eps_k, (N,)
    status: str                 # solved | fallback:<reason> | stop:infinite_margin
    iterations: int
    setup_ms: float             # half-spaces, linearisation, data update
    solve_ms: float
    total_ms: float

    @property
    def slack_active(self) -> bool:
        return self.slack_shared + float(self.slacks.max(initial=0.0)) > _SLACK_ACTIVE

    @property
    def failed(self) -> bool:
        return self.status.startswith("fallback")


def _buffered(fn: ca.Function):
    """Zero-copy evaluation of a CasADi Function into numpy arrays (``Function.buffer``)."""
    buf, evaluate = fn.buffer()
    args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
    outs = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
    for i, a in enumerate(args):
        buf.set_arg(i, memoryview(a))
    for i, o in enumerate(outs):
        buf.set_res(i, memoryview(o))
    return args, outs, evaluate, buf


class _NotBuilt(Exception):
    """The C compiler is missing or failed (already logged)."""


def _compiled(fn: ca.Function) -> ca.Function:
    """``fn`` as C code compiled to a shared library (CasADi ``CodeGenerator`` + ``external``),
    cached in ``$KCPMPC_CACHE/compiled`` under the hash of the generated code; ``fn`` itself
    when no compiler works.

    A cached library is loaded only when verified, so a library planted in the cache is never
    loaded: the directory (created 0700), the library and its sidecar ``<name>.sha256`` must
    belong to this user and be writable by no one else, and the sidecar, written atomically after
    a build by this code, must hold the library's SHA-256. Anything else is rebuilt. (Whoever can
    write as this user can also run code as this user; nothing protects against that.) The build
    happens in the cache directory itself, so the final rename never crosses file systems; a
    cache that cannot be used is warned about and the library is built in a private temporary
    directory and loaded from there."""
    from .atomic import OutputError, atomic_path, atomic_write

    cg = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
    cg.add(fn)
    code = cg.dump()
    root = Path(os.environ.get("KCPMPC_CACHE", Path.home() / ".cache" / "kcpmpc")) / "compiled"
    name = f"{fn.name()}_{hashlib.sha256(code.encode()).hexdigest()[:16]}"
    lib, sidecar = root / f"{name}.so", root / f"{name}.sha256"

    def private(path: Path) -> bool:
        st = path.stat()
        return st.st_uid == os.getuid() and not st.st_mode & 0o022

    def build(out: Path) -> bool:
        compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
        if compiler is None:
            log.warning("no C compiler found; the MPC uses CasADi's virtual machine")
            return False
        src = out.with_suffix(".c")
        try:
            src.write_text(code)
            proc = subprocess.run([compiler, "-O2", "-shared", "-fPIC", "-o", str(out), str(src)],
                                  capture_output=True, text=True)
        finally:
            src.unlink(missing_ok=True)
        if proc.returncode != 0:
            log.warning("compiling the MPC data function failed (%s); using CasADi's virtual "
                        "machine", proc.stderr.strip().splitlines()[-1:] or proc.returncode)
        return proc.returncode == 0

    try:
        root.mkdir(mode=0o700, parents=True, exist_ok=True)
        if not private(root):
            raise OutputError(f"{root} is not private to this user")
        if lib.is_file() and sidecar.is_file() and private(lib) and private(sidecar) and \
                sidecar.read_text().strip() == hashlib.sha256(lib.read_bytes()).hexdigest():
            return ca.external(fn.name(), str(lib))
        try:
            with atomic_path(lib) as tmp:
                if not build(tmp):
                    raise _NotBuilt
        except _NotBuilt:
            return fn
        with atomic_write(sidecar) as f:
            f.write(hashlib.sha256(lib.read_bytes()).hexdigest() + "\n")
        return ca.external(fn.name(), str(lib))
    except (OSError, OutputError) as exc:
        log.warning("the compiled-function cache %s is not usable (%s); building privately", root, exc)
    with tempfile.TemporaryDirectory() as tmp:  # 0700; the library is loaded before it is removed
        out = Path(tmp) / f"{name}.so"
        return ca.external(fn.name(), str(out)) if build(out) else fn


def _pattern(sparsity: ca.Sparsity, diagonal: bool = False) -> sp.csc_matrix:
    """A scipy CSC matrix with CasADi's sparsity and placeholder values (OSQP keeps every
    structural entry, so later ``update``s of the nonzeros line up; CasADi and scipy both store
    column-compressed with sorted rows, hence the same nonzero order)."""
    rows, cols = sparsity.get_triplet()
    values = np.where(np.array(rows) == np.array(cols), 1.0, 1e-3) if diagonal else np.ones(len(rows))
    M = sp.csc_matrix((values, (rows, cols)), shape=sparsity.shape)
    if not (np.array_equal(M.indices, sparsity.row()) and np.array_equal(M.indptr, sparsity.colind())):
        raise RuntimeError("sparsity order of CasADi and scipy differ")
    return M


def _casadi_signed_distance(obstacle, p, offset):
    """Exact signed distance from p to ``obstacle`` translated by ``offset``, in CasADi (the
    square root is smoothed by 1e-16 m^2, i.e. at most 1e-8 m, so that it is differentiable)."""
    if isinstance(obstacle, Circle):
        d = p - (ca.DM(obstacle.center) + offset)
        return ca.sqrt(ca.sumsqr(d) + 1e-16) - obstacle.radius
    if isinstance(obstacle, Polygon):
        v = obstacle.vertices
        faces, seg2 = [], []
        for i in range(len(v)):
            a, b = v[i], v[(i + 1) % len(v)]
            e = b - a
            n = np.array([e[1], -e[0]]) / np.linalg.norm(e)  # outward for CCW
            q = p - (ca.DM(a) + offset)
            faces.append(ca.dot(ca.DM(n), q))
            s = ca.fmin(ca.fmax(ca.dot(ca.DM(e), q) / float(e @ e), 0), 1)
            seg2.append(ca.sumsqr(q - s * ca.DM(e)))
        outside = ca.sqrt(ca.mmin(ca.vertcat(*seg2)) + 1e-16)
        face = ca.mmax(ca.vertcat(*faces))
        return ca.if_else(face > 0, outside, face)
    raise ValueError(f"the nonlinear MPC supports circles and polygons, got {type(obstacle).__name__}")


class MPC:
    """Koopman MPC for one task: a model, the obstacles' shapes, the workspace and a robot radius.

    ``step(x, reference, t)`` is the one call per control step; it never raises on a solver
    problem: it applies the shifted previous plan (or the system's stop input) and counts it.
    ``delta`` is the tightening margin Delta, a number or one per horizon step; an infinite margin
    means "stop safely".
    """

    def __init__(self, model, system, obstacles: Sequence = (), workspace: Optional[Workspace] = None,
                 radius: float = 0.0, delta=0.0, settings: Optional[MPCSettings] = None):
        if not hasattr(model, "A_"):
            raise ValueError("model is not fitted; call fit or fit_trajectories first")
        if (model.n_x_, model.n_u_) != (system.n_x, system.n_u):
            raise ValueError(f"model has state/input sizes ({model.n_x_}, {model.n_u_}), the system "
                             f"{system.name} ({system.n_x}, {system.n_u})")
        if not (np.isfinite(radius) and radius >= 0):
            raise ValueError(f"radius must be a finite number >= 0, got {radius!r}")
        self.model, self.system = model, system
        self.settings = settings or MPCSettings()
        self.obstacles = list(obstacles)
        self.obstacle_set = ObstacleSet(self.obstacles)
        self.workspace = workspace
        self.radius = float(radius)
        self.dt = system.dt
        N, p, m = self.settings.horizon, model.lift_dim_, model.n_u_
        self.N, self.p, self.m = N, p, m
        self.condensed = self.settings.formulation == "condensed"
        self.n_w = m * N + (0 if self.condensed else p * N) + 1 + N
        self._pos = list(system.position_indices)
        self._lead = self.dt * np.arange(1, N + 1)
        self._zero_slacks = np.zeros(1 + N)
        self._static = not any(ob.moving for ob in self.obstacles)
        self._static_offsets = np.zeros(2 * len(self.obstacles) * N)
        self._centres = np.array([ob.center_at(0.0) for ob in self.obstacles], dtype=float).reshape(-1, 2)
        self.set_delta(delta)
        self._build()
        self.reset()

    # -- settings that change between steps ------------------------------------------------
    def set_delta(self, delta) -> None:
        d = np.asarray(delta, dtype=float)
        if d.ndim == 0:
            d = np.full(self.N, float(d))
        if d.shape != (self.N,) or np.any(np.isnan(d)) or np.any(d < 0):
            raise ValueError(f"delta must be a number >= 0 or {self.N} of them, got {delta!r}")
        self.delta = d

    def reset(self) -> None:
        """Forget the previous plan and the solver's adapted state: a new run starts as a fresh
        controller would (same numbers whether or not the MPC object is reused)."""
        self._w = None
        self._y = None
        self._lam_x = None
        self._u_prev = np.zeros(self.m)
        self.failures = 0
        if self.settings.constraint == "halfspace":
            self._solver.update_settings(rho=self._osqp_settings.get("rho", 0.1))
            self._solver.warm_start(x=np.zeros(self.n_w), y=np.zeros(self._m_rows))

    # -- the symbolic problem, shared by both forms --------------------------------------------
    def _build(self) -> None:
        s, N, p, m = self.settings, self.N, self.p, self.m
        model = self.model
        fns = model.casadi_functions()
        F = fns["step"]
        zs, us = ca.SX.sym("z", p), ca.SX.sym("u", m)
        zn = F(zs, us)
        lin = ca.Function("lin", [zs, us], [ca.jacobian(zn, zs), ca.jacobian(zn, us), zn])

        U = ca.SX.sym("U", m, N)
        Z = ca.SX.sym("Z", p, 0 if self.condensed else N)
        eps_s = ca.SX.sym("eps_s")
        eps = ca.SX.sym("eps", N)
        w = ca.vertcat(ca.vec(U), ca.vec(Z), eps_s, eps)

        x_meas = ca.SX.sym("x", model.n_x_)  # the measured state
        ubar = ca.SX.sym("ubar", m, N)       # the previous plan's inputs, shifted one step
        ref = ca.SX.sym("ref", 2, N)
        u_prev = ca.SX.sym("u_prev", m)
        delta = ca.SX.sym("delta", N)
        offsets = ca.SX.sym("offsets", 2 * len(self.obstacles), N)  # predicted obstacle motion
        self._params = [x_meas, ubar, ref, u_prev, delta, offsets]
        # lift the measurement and roll the shifted plan out from it: z_0..z_N (Algorithm 1, l. 7)
        z0 = fns["lift"](x_meas)
        zbar = ca.horzcat(z0, fns["step"].mapaccum(N)(z0, ubar))
        self._prep = _buffered(ca.Function("prep", [x_meas, ubar], [zbar]))

        Cp = ca.DM(model.C_[self._pos])
        R = np.broadcast_to(np.asarray(s.input_weight, dtype=float), (m,))
        J = 0
        dyn, pos = [], []
        z_prev = z0
        for k in range(N):
            Ak, Bk, fk = lin(zbar[:, k], ubar[:, k])
            dk = fk - ca.mtimes(Ak, zbar[:, k]) - ca.mtimes(Bk, ubar[:, k])
            z_next = ca.mtimes(Ak, z_prev) + ca.mtimes(Bk, U[:, k]) + dk
            if self.condensed:
                z_prev = z_next
            else:
                dyn.append(Z[:, k] - z_next)
                z_prev = Z[:, k]
            pk = ca.mtimes(Cp, z_prev)
            pos.append(pk)
            wk = s.terminal_weight if k == N - 1 else s.position_weight
            J += wk * ca.sumsqr(pk - ref[:, k]) + ca.sumsqr(np.sqrt(R) * U[:, k])
            J += s.rate_weight * ca.sumsqr(U[:, k] - (u_prev if k == 0 else U[:, k - 1]))
        J += s.slack_quadratic * (eps_s ** 2 + ca.sumsqr(eps)) + s.slack_linear * (eps_s + ca.sum1(eps))

        # the safety function: exact (nonlinear) or its expansion at the shifted plan (half-space);
        # the only place where the two forms differ
        ps, os_ = ca.SX.sym("p", 2), ca.SX.sym("o", 2)
        distances = []
        for ob in self.obstacles:
            h = _casadi_signed_distance(ob, ps, os_) - self.radius
            distances.append(ca.Function("h", [ps, os_], [h, ca.gradient(h, ps)]))
        safety = []
        for k in range(N):
            pbar = ca.mtimes(Cp, zbar[:, k + 1])
            hk = []
            for j, h in enumerate(distances):
                off = offsets[2 * j:2 * j + 2, k]
                if s.constraint == "nonlinear":
                    hk.append(h(pos[k], off)[0])
                else:
                    h0, grad = h(pbar, off)
                    hk.append(h0 + ca.dot(grad, pos[k] - pbar))
            if self.workspace is not None:  # a box: exact and linear in both forms
                Aw, cw = self.workspace.halfspaces(self.radius)
                hk.append(ca.mtimes(ca.DM(Aw), pos[k]) + ca.DM(cw))
            safety.append(ca.vertcat(*hk) if hk else ca.SX(0, 1))
        # every safety row: h + eps_s + eps_k - Delta_k >= 0
        g_safe = ca.vertcat(*[safety[k] + eps_s + eps[k] - delta[k] for k in range(N)])
        g_dyn = ca.vertcat(*dyn) if dyn else ca.SX(0, 1)
        g_slack = eps_s + eps  # <= eps_max
        theta = ca.vertcat(*[ca.vec(q) for q in self._params])
        self._n_safe = int(g_safe.numel())
        self._plan_fn = _buffered(ca.Function("plan", [w, theta], [ca.horzcat(*pos)]))

        nz = Z.numel()
        lbw = np.concatenate([np.tile(self.system.u_lower, N), np.full(nz, -np.inf), np.zeros(1 + N)])
        ubw = np.concatenate([np.tile(self.system.u_upper, N), np.full(nz, np.inf), np.full(1 + N, np.inf)])
        if s.constraint == "halfspace":
            self._build_qp(w, theta, J, g_dyn, g_safe, g_slack, lbw, ubw)
        else:
            self._build_nlp(w, theta, J, g_dyn, g_safe, g_slack, lbw, ubw)

    def _build_qp(self, w, theta, J, g_dyn, g_safe, g_slack, lbw, ubw) -> None:
        """Sparse QP data from the CasADi expressions, once; numbers per step into buffers."""
        s, n = self.settings, self.n_w
        bounded = np.flatnonzero(np.isfinite(lbw) | np.isfinite(ubw))
        g = ca.vertcat(g_dyn, g_safe, g_slack, w[bounded.tolist()])  # bounds as identity rows
        Ajac = ca.jacobian(g, w)
        Hess, grad = ca.hessian(J, w)
        P = ca.triu(Hess)  # depends on theta when the condensed model varies over time
        zero = ca.DM.zeros(n)
        g0 = ca.substitute(g, w, zero)
        q = ca.substitute(grad, w, zero)
        self._qp_fn = ca.Function("qp_data", [theta], [q, Ajac, -g0, P],
                                  ["theta"], ["q", "A", "minus_g0", "P"], {"cse": True})
        fn = _compiled(self._qp_fn) if s.compile else self._qp_fn
        self._qp_args, self._qp_outs, self._qp_eval, self._qp_buf = _buffered(fn)
        self._p_varies = bool(ca.depends_on(P, theta))
        nd, ns = int(g_dyn.numel()), self._n_safe
        self._lo_const = np.concatenate([np.zeros(nd), np.zeros(ns), np.full(self.N, -np.inf), lbw[bounded]])
        self._hi_const = np.concatenate([np.zeros(nd), np.full(ns, np.inf),
                                         np.full(self.N, s.slack_max), ubw[bounded]])
        A0, P0 = _pattern(Ajac.sparsity()), _pattern(P.sparsity(), diagonal=True)
        self._m_rows = A0.shape[0]
        # eps_abs 1e-3, eps_rel 1e-4: OSQP's default eps_rel 1e-3 scales with the lifted states
        # (up to ~10) and let a plan cut Delta by a millimetre (a 0.8 mm overlap head-on at
        # Delta = 1 mm); 1e-4 on both took a quarter more iterations.
        # scaling=4: OSQP re-equilibrates on every matrix update, which costs (3x the update at
        # scaling=10), but without it the iteration count has a heavy tail (p95 of the step
        # 10 ms against 1.3 ms on dynamic_sequence); 4 was the best median and tail measured
        settings = dict(eps_abs=1e-3, eps_rel=1e-4, max_iter=4000, check_termination=5, scaling=4,
                        polishing=False, warm_starting=True, verbose=False, adaptive_rho=True)
        settings.update(s.osqp)
        self._osqp_settings = settings
        # the safety rows hold to the solver's absolute tolerance: tighten them by it, so that a
        # plan at the tolerance still keeps Delta
        self._lo_const[nd:nd + ns] += float(settings["eps_abs"])
        self._solver = osqp.OSQP()
        self._osqp_inf = float(self._solver.constant("OSQP_INFTY"))
        self._solver.setup(P=P0, q=np.zeros(n), A=A0, l=np.full(self._m_rows, -np.inf),
                           u=np.full(self._m_rows, np.inf), **settings)
        if not self._p_varies:  # the constant Hessian's numbers, once
            self._solver.update(Px=np.asarray(ca.Function("P", [], [P])()["o0"].nonzeros(), float))

    def _build_nlp(self, w, theta, J, g_dyn, g_safe, g_slack, lbw, ubw) -> None:
        g = ca.vertcat(g_dyn, g_safe, g_slack)
        nd, ns = int(g_dyn.numel()), self._n_safe
        self._lbg = np.concatenate([np.zeros(nd), np.zeros(ns), np.full(self.N, -np.inf)])
        self._ubg = np.concatenate([np.zeros(nd), np.full(ns, np.inf), np.full(self.N, self.settings.slack_max)])
        self._lbw, self._ubw = lbw, ubw
        # tuned for the warm-started MPC (measured on dynamic_sequence: mu_init 1e-5 took 3.8 ms
        # per step at the median, 1e-3 7.2 ms, adaptive mu 7.1 ms; tol 1e-4 changed nothing)
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": 1e-6, "ipopt.acceptable_tol": 1e-4, "ipopt.max_iter": 200,
                "ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-6,
                "ipopt.warm_start_mult_bound_push": 1e-6, "ipopt.mu_init": 1e-5,
                "ipopt.linear_solver": "mumps"}
        opts.update({k if k.startswith("ipopt.") else f"ipopt.{k}": v for k, v in self.settings.ipopt.items()})
        self._nlp = ca.nlpsol("mpc_nlp", "ipopt", {"x": w, "p": theta, "f": J, "g": g}, opts)

    # -- one control step ------------------------------------------------------------------------
    @staticmethod
    def _shifted(v, width, count):
        """Shift a stacked (count x width) block one step ahead, repeating the last entry."""
        return np.concatenate([v[width:count * width], v[(count - 1) * width:count * width]])

    def _unpack(self, w):
        """Inputs (N, m), lifted states (N, p) or (0, p) when condensed, eps_s, eps (N,)."""
        N, m = self.N, self.m
        U = w[:m * N].reshape(N, m)
        Z = w[m * N:-(N + 1)].reshape(-1, self.p)
        return U, Z, float(w[-(N + 1)]), w[-N:]

    def _theta(self, x, ubar, ref, t, obstacles=None) -> np.ndarray:
        """Stack the parameters as CasADi's column-major ``vec``: a row-major (N, n) array
        ravelled equals vec of its (n, N) transpose. Obstacles move with their measured
        velocity over the horizon."""
        if obstacles is not None:
            offsets = self._measured_offsets(obstacles)
        elif self._static:
            offsets = self._static_offsets
        else:
            offsets = self.obstacle_set.predicted_offsets(t, self._lead).ravel()
        return np.concatenate([x, ubar, ref.ravel(), self._u_prev, self.delta, offsets])

    def _measured_offsets(self, obstacles) -> np.ndarray:
        """Offsets (N, M, 2) from the shapes built in to the measured obstacles, extrapolated with
        their measured velocities: (centre now - centre built) + lead * velocity now."""
        if len(obstacles) != len(self.obstacles):
            raise ValueError(f"step: {len(obstacles)} measured obstacles, the MPC was built for "
                             f"{len(self.obstacles)}")
        if not self.obstacles:
            return self._static_offsets
        now = np.array([ob.center_at(0.0) for ob in obstacles], dtype=float)
        velocity = np.array([ob.velocity_at(0.0) for ob in obstacles], dtype=float)
        return (now - self._centres + self._lead[:, None, None] * velocity).ravel()

    def step(self, x: np.ndarray, reference: np.ndarray, t: float = 0.0,
             obstacles: Optional[Sequence] = None) -> MPCStep:
        """Solve the MPC at state ``x`` toward ``reference`` ((2,) or (N, 2)) at time ``t``.

        ``obstacles``: the obstacles as measured now (a ``Plant``'s snapshots, in the order and
        with the shapes the MPC was built with); their positions and velocities replace the
        built-in motion model evaluated at ``t``."""
        t_start = time.perf_counter()
        N, m = self.N, self.m
        x = np.asarray(x, dtype=float)
        ref = np.asarray(reference, dtype=float)
        if x.shape != (self.model.n_x_,) or ref.shape not in ((2,), (N, 2)):
            raise ValueError(f"step needs x of shape ({self.model.n_x_},) and a reference of shape "
                             f"(2,) or ({N}, 2), got {x.shape} and {ref.shape}")
        ref = np.tile(ref, N) if ref.shape == (2,) else ref.ravel()
        if not np.all(np.isfinite(self.delta)):
            return self._stop(x, "stop:infinite_margin", t_start)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(ref))):
            return self._fallback(x, "nan_input", t_start, 0.0)
        ubar = np.zeros(N * m) if self._w is None else self._shifted(self._w[:m * N], m, N)
        theta = self._theta(x, ubar, ref, t, obstacles)
        if self.settings.constraint == "halfspace":
            return self._step_qp(x, theta, t_start)
        return self._step_nlp(x, ubar, theta, t_start)

    def _osqp_extension(self):
        """OSQP's compiled solver object behind its Python interface, when ``self._solver`` is a
        plain ``osqp.OSQP``. The per-step calls go to it directly: the interface's bookkeeping
        around ``update`` and ``solve`` (constants looked up, a results namespace built) cost
        about a tenth of the whole step. Anything else (a wrapped or patched solver) goes through
        the public interface."""
        solver = self._solver
        if type(solver) is not osqp.OSQP or "solve" in vars(solver) or "update" in vars(solver):
            return None
        ext = getattr(solver, "_solver", None)
        needed = ("update_data_vec", "update_data_mat", "warm_start", "solve", "solution", "info")
        return ext if all(hasattr(ext, a) for a in needed) else None

    def _step_qp(self, x, theta, t_start) -> MPCStep:
        self._qp_args[0][:] = theta
        self._qp_eval()
        q, Ax, minus_g0, Px = self._qp_outs
        lo, hi = self._lo_const + minus_g0, self._hi_const + minus_g0
        Px = Px if self._p_varies else None
        warm = None if self._w is None else (self._shift_w(self._w), self._y)
        ext = self._osqp_extension()
        if ext is not None:
            ext.update_data_vec(q=q, l=np.maximum(lo, -self._osqp_inf), u=np.minimum(hi, self._osqp_inf))
            ext.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)
            if warm is not None:
                ext.warm_start(*warm)
            t_setup = time.perf_counter()
            ext.solve()
            info, x_opt, y_opt = ext.info, ext.solution.x, ext.solution.y
        else:
            extra = {} if Px is None else {"Px": Px}
            self._solver.update(q=q, l=lo, u=hi, Ax=Ax, **extra)
            if warm is not None:
                self._solver.warm_start(x=warm[0], y=warm[1])
            t_setup = time.perf_counter()
            res = self._solver.solve(raise_error=False)
            info, x_opt, y_opt = res.info, res.x, res.y
        t_solve = time.perf_counter()
        solve_ms = 1e3 * (t_solve - t_setup)
        if info.status_val not in (1, 2) or not np.all(np.isfinite(x_opt)):  # solved (inaccurate)
            return self._fallback(x, str(info.status).replace(" ", "_"), t_start, solve_ms, t_setup)
        self._w, self._y = np.array(x_opt), np.array(y_opt)
        return self._result(x, theta, "solved", int(info.iter), t_start, t_setup, t_solve)

    def _step_nlp(self, x, ubar, theta, t_start) -> MPCStep:
        args = dict(p=theta, lbx=self._lbw, ubx=self._ubw, lbg=self._lbg, ubg=self._ubg)
        if self._w is None:  # first step: start from the rolled-out plan
            (x_arg, u_arg), (zbar,), evaluate, _ = self._prep
            x_arg[:], u_arg[:] = x, ubar
            evaluate()
            zb = np.zeros(0) if self.condensed else zbar[self.p:].copy()
            args["x0"] = np.concatenate([ubar, zb, np.zeros(1 + self.N)])
        else:
            args.update(x0=self._shift_w(self._w), lam_g0=self._y, lam_x0=self._lam_x)
        t_setup = time.perf_counter()
        try:
            sol = self._nlp(**args)
            stats = self._nlp.stats()
            ok = stats.get("success", False) or stats.get("return_status") == "Solved_To_Acceptable_Level"
            w = np.asarray(sol["x"]).ravel()
        except RuntimeError as exc:  # IPOPT evaluation errors
            ok, stats, w = False, {"return_status": f"error:{exc}"}, None
        t_solve = time.perf_counter()
        if not ok or not np.all(np.isfinite(w)):
            return self._fallback(x, str(stats.get("return_status")), t_start, 1e3 * (t_solve - t_setup), t_setup)
        self._w = w
        self._y = np.asarray(sol["lam_g"]).ravel()
        self._lam_x = np.asarray(sol["lam_x"]).ravel()
        return self._result(x, theta, "solved", int(stats.get("iter_count", 0)), t_start, t_setup, t_solve)

    def _shift_w(self, w):
        """The previous solution shifted one step (the warm start); slacks start at zero."""
        N, p, m = self.N, self.p, self.m
        parts = [w[m:m * N], w[m * (N - 1):m * N]]
        if not self.condensed:
            z = w[m * N:m * N + p * N]
            parts += [z[p:], z[-p:]]
        return np.concatenate(parts + [self._zero_slacks])

    def _result(self, x, theta, status, iterations, t_start, t_setup, t_solve) -> MPCStep:
        U, _, eps_s, eps = self._unpack(self._w)
        (w_arg, theta_arg), (positions,), evaluate, _ = self._plan_fn
        w_arg[:], theta_arg[:] = self._w, theta
        evaluate()
        self._plan = positions.reshape(self.N, 2).copy()
        plan = np.vstack([x[self._pos], self._plan])
        u = self.system.clip_input(U[0])
        self._u_prev = u
        return MPCStep(u=u, plan=plan, inputs=U.copy(), slack_shared=max(eps_s, 0.0),
                       slacks=np.maximum(eps, 0.0), status=status, iterations=iterations,
                       setup_ms=1e3 * (t_setup - t_start), solve_ms=1e3 * (t_solve - t_setup),
                       total_ms=1e3 * (time.perf_counter() - t_start))

    def _fallback(self, x, reason, t_start, solve_ms, t_setup=None) -> MPCStep:
        """Safe fallback: the next input of the shifted previous plan, else the stop input."""
        self.failures += 1
        log.warning("MPC step failed (%s); applying the %s", reason,
                    "shifted previous plan" if self._w is not None else "stop input")
        if self._w is not None:
            self._w = self._shift_w(self._w)
            U = self._unpack(self._w)[0]
            u = self.system.clip_input(U[0])
            self._plan = np.vstack([self._plan[1:], self._plan[-1:]])
            plan = np.vstack([x[self._pos], self._plan])
        else:
            u = self.system.stop_input(x)
            plan = np.full((self.N + 1, 2), np.nan)
            U = np.tile(u, (self.N, 1))
        self._u_prev = u
        t_setup = t_setup or time.perf_counter()
        return MPCStep(u=u, plan=plan, inputs=U, slack_shared=0.0, slacks=np.zeros(self.N),
                       status=f"fallback:{reason}", iterations=0, setup_ms=1e3 * (t_setup - t_start),
                       solve_ms=solve_ms, total_ms=1e3 * (time.perf_counter() - t_start))

    def _stop(self, x, status, t_start) -> MPCStep:
        u = self.system.stop_input(x)
        self._u_prev = u
        self._w = None
        ms = 1e3 * (time.perf_counter() - t_start)
        return MPCStep(u=u, plan=np.full((self.N + 1, 2), np.nan), inputs=np.tile(u, (self.N, 1)),
                       slack_shared=0.0, slacks=np.zeros(self.N), status=status, iterations=0,
                       setup_ms=ms, solve_ms=0.0, total_ms=ms)
