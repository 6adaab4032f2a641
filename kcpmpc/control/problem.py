"""The MPC problem of the paper (eq. 6 with the softened constraints 7-8), written once in CasADi.

    min  sum_k w_k ||(C_p z_k - r_k) / L||^2 + ||u_k / h||_R^2 + ||(u_k - u_{k-1}) / h||_Rd^2
         + ||(u_k - ubar_k) / h||_Rp^2 + S (eps_0^2 + eps_s^2) + rho (eps_0 + eps_s)
    s.t. z_{k+1} = A_k z_k + B_k u_k + d_k          (the lifted model, linearised along the
                                                     previous plan: exact for a linear lift)
         h_j(C_p z_k) + e_k >= Delta_k + R_jk        (every obstacle j, R_jk its region
                                                     radius at step k; the workspace with R = 0)
         x_min - e_k <= C_x z_k <= x_max + e_k       (declared state limits,
                                                     tightened by the calibrated state errors)
         -dt r <= u_k - u_{k-1} <= dt r                  (declared input rates r, from the
                                                     input applied last u_{-1}; hard)
         u_min <= u_k <= u_max,  u_{N-1} = u_stop    (the terminal condition: the plan ends at
                                                     rest, ``terminal_input``; hard)
         0 <= eps_0, eps_s <= eps_max,  e_0 = eps_0, e_k = eps_s (k >= 1)

on normalised quantities: positions in units of the length scale L (``MPCSettings.length_scale``),
each input in units of its half range h = (u_max - u_min) / 2 (the scaling of acados and do-mpc),
so one set of weights suits body speeds, wheel speeds, accelerations and steering angles alike.

The QP and the NLP are this one problem; they differ only in the safety function h:

* ``halfspace``: h_j(p) = sd_j(pbar_k) + grad sd_j(pbar_k)' (p - pbar_k), the first-order
  expansion of the same signed distance at the previous plan's position pbar_k (shifted by one
  step). The signed distance to a convex obstacle is convex, so this half-space a'p + c
  (||a|| = 1) is a lower bound of it everywhere and tight at pbar_k: the convex feasible set of
  Liu et al. 2018, the same half-space as ``Obstacle.halfspace``. The problem is then a convex QP.
* ``nonlinear``: h_j(p) = the exact signed distance to obstacle j.

The bilinear model z+ = A z + B u + sum_i u_i H_i z is linearised (by CasADi's Jacobians of the
model's step function) along the previous plan shifted by one step, rolled out from the measured
state: a time-varying linear model, still one QP per step. The proximal term Rp on the inputs'
step from that plan ubar (``MPCSettings.proximal_weight``) is the damping of sequential convex
programming: it keeps successive linearisations from answering each other in a cycle. Two slacks soften the rows, each with
a quadratic plus an exact L1 penalty and bounded (``_step_slacks``): the first step's rows (the
position p_1 the applied input reaches) have their own eps_0, so an infeasible tail does not
relax the applied step, and the later steps' rows share eps_s (the shared slack of Zeilinger et
al. 2014, without their per-step ones: a slack per step adds N - 1 variables to a QP whose
update and factorisation grow with the square and the cube of its size, and under an exact
penalty every slack is zero wherever its rows can be kept). With the terminal condition the MPC
is recursively feasible for static obstacles and an exact model (``terminal_input``).

``MPCProblem`` holds the expressions (the cost and the safety rows written once in the plan's
positions, ``_positions_cost_safety``); ``qp_data`` derives the QP's sparse data (P, q, A, l, u)
as one CasADi function of the parameters (for the condensed form from the condensing's structure),
``nlp`` the NLP for ``nlpsol``. Decision variables
w = [vec(U), vec(Z), eps_s, eps_0] (Z empty when condensed); parameters
theta = [x, vec(ubar), vec(ref), u_prev, delta, then per slot group vec(params), vec(translations),
vec(radii)]: the obstacles enter through a fixed number of slots per kind (``SlotGroup``: the kind,
its count and its slot size), each slot the kind's parameters (``Obstacle.pack``), its translation
per step (the predicted motion) and its region radius per step R_jk (the conformal region of its
predicted position, ``kcpmpc.prediction``; 0 without one), that the MPC fills every step; the
safety function of a slot is the kind's ``casadi_distance`` (one row per convex piece), and its
row at step k reads h_j + e_k >= Delta_k + R_jk. A long robot's rows are written per
covering disc of its footprint (``kcpmpc.world.footprint``), at the disc's centre, a function of
the plan's pose.
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple, Type

import casadi as ca
import numpy as np

from ..core import check_terminal
from ..world import Footprint, Obstacle, Workspace, disc_centres, named_limits

__all__ = ["MPCProblem", "QPStructure", "SlotGroup", "shared_problem", "limit_bounds", "terminal_input",
           "CONSTRAINT_FORMS", "FORMULATIONS"]

CONSTRAINT_FORMS = ("halfspace", "nonlinear")
FORMULATIONS = ("condensed", "sparse")
#: the settings that enter the problem's expressions (the rest choose back-ends and behaviour)
PROBLEM_SETTINGS = ("horizon", "position_weight", "terminal_weight", "input_weight", "rate_weight",
                    "length_scale", "slack_quadratic", "slack_linear", "slack_max", "terminal", "proximal_weight")
#: problems kept by ``shared_problem`` per process (least recently used dropped first)
SHARED_PROBLEMS = 16
_SHARED: "OrderedDict[str, MPCProblem]" = OrderedDict()


@dataclass(frozen=True)
class SlotGroup:
    """``count`` slots of one obstacle kind, each holding ``kind.param_count(size)`` parameters
    (``size`` the kind's slot size key: a polygon's edge count) and a translation per step."""

    kind: Type[Obstacle]
    count: int
    size: int

    def distance(self) -> ca.Function:
        """The kind's CasADi signed distance as a function (p, params) -> rows."""
        p, f = ca.SX.sym("p", 2), ca.SX.sym("f", self.kind.param_count(self.size))
        return ca.Function(f"h_{self.kind.shape}", [p, f], [self.kind.casadi_distance(p, f, self.size)])


@dataclass
class QPStructure:
    """The QP of a step: ``data`` maps theta to (q, A, minus_g0, P, G, g) nonzeros (A and P sparse
    with the sparsity of ``data``'s outputs, P the upper triangle; the plan's positions
    [p_1; ...; p_N] = G w + g, G dense column-major), as a straight-line SX function for CasADi's
    virtual machine; ``codegen`` is the same function to generate C code from
    (``MPCSettings(compile=True)``); the rows' bounds are l = lo + minus_g0, u = hi + minus_g0.
    Rows: dynamics (``n_dyn``, equalities), safety (``n_safe``, from row ``n_dyn``), variable bounds
    (the slacks' among them) as identity rows.

    Both are ``assemble(theta, *condense(theta))``: ``condense`` (the condensed form; None for
    the sparse one) is an MX graph of loops and calls, ``assemble`` a straight-line SX function
    (see ``MPCProblem._condensed_data``). ``composed(post)`` gives both for the outputs
    ``post(q, A, minus_g0, P)`` (a back-end's ``layout``) followed by G, g."""

    condense: Optional[ca.Function]
    assemble: ca.Function
    lo: np.ndarray
    hi: np.ndarray
    n_dyn: int
    n_safe: int
    p_varies: bool

    def __post_init__(self):
        self._composed: "OrderedDict[str, Tuple[ca.Function, ca.Function]]" = OrderedDict()
        self.data, self.codegen = self.composed(None)

    def composed(self, post: Optional[ca.Function]) -> Tuple[ca.Function, ca.Function]:
        """(straight-line SX function, function for code generation) of theta -> the outputs of
        ``post`` applied to (q, A, minus_g0, P), then G and g; ``post`` None keeps the six. Kept
        for an equal ``post`` (by its serialisation: the MPCs of one problem and back-end share
        them)."""
        try:
            key = "" if post is None else post.serialize()
        except RuntimeError:  # a function that cannot be serialised (a callback): not kept
            return self._compose(post)
        if key not in self._composed:
            self._composed[key] = self._compose(post)
            while len(self._composed) > SHARED_PROBLEMS:
                self._composed.popitem(last=False)
        return self._composed[key]

    def _compose(self, post: Optional[ca.Function]) -> Tuple[ca.Function, ca.Function]:
        a = self.assemble
        args = [ca.SX.sym(a.name_in(i), a.sparsity_in(i)) for i in range(a.n_in())]
        outs: list = list(a(*args))
        names = a.name_out()
        if post is not None:
            outs = [*post(*outs[:4]), *outs[4:]]
            names = [*post.name_out(), *names[4:]]
        tail = ca.Function("qp_data" if self.condense is None else "qp_assemble", args, outs,
                           a.name_in(), names, {"cse": True})
        if self.condense is None:
            return tail, tail
        theta = ca.MX.sym("theta", self.condense.sparsity_in(0))
        codegen = ca.Function("qp_data", [theta], list(tail(theta, *self.condense(theta))),
                              ["theta"], names)
        return codegen.expand(), codegen


def _step_slacks(eps_s, eps_0, N: int):
    """The slack of each of the N steps' rows (safety and state limits): the first step's (the
    position p_1 that the applied input u_0 reaches) its own eps_0, every later step's the
    shared eps_s. A shared slack relaxes every row it enters, so one that entered the first
    step's would let a tail that cannot be kept (a plan whose end cannot stay clear) pull the
    applied input into an obstacle at no cost. With a slack of its own under the exact L1
    penalty rho, the first step is relaxed only where keeping its rows would cost the rest
    of the problem more than rho per unit (Fletcher 1987, sec. 14.3), which the tracking
    cost does not reach, so in effect only as its own rows need. The tail's rows are relaxed
    by their largest shortfall together (an L-infinity penalty of the tail's violations)."""
    return ca.vertcat(eps_0, *([eps_s] * (N - 1)))


class MPCProblem:
    """The symbolic problem for a model, its system, obstacles, workspace and robot radius.

    ``constraint`` picks the safety function (``halfspace`` or ``nonlinear``), ``condensed``
    whether the lifted states are eliminated. Everything else is shared by the two forms.
    ``footprint`` (``kcpmpc.world.Footprint``): a long robot's covering discs, each with the
    rows of a disc robot of ``radius`` (the discs' radius) at its centre, a function of the
    pose (the readout then adds the heading); None: one disc of ``radius`` at the state point.
    """

    def __init__(self, model, system, slots: Sequence[SlotGroup], workspace: Optional[Workspace],
                 radius: float, settings, constraint: str, condensed: bool,
                 footprint: Optional[Footprint] = None):
        s = settings
        offsets = _turning_offsets(system, footprint)
        N, p, m = s.horizon, model.lift_dim_, model.n_u_
        self.N, self.p, self.m, self.condensed = N, p, m, condensed
        fns = model.casadi_functions()
        F = fns["step"]
        zs, us = ca.SX.sym("z", p), ca.SX.sym("u", m)
        zn = F(zs, us)
        # one step of the model and its Jacobians: z+ = f(z, u), A = df/dz, B = df/du
        lin = ca.Function("lin", [zs, us], [zn, ca.jacobian(zn, zs), ca.jacobian(zn, us)])

        U = ca.SX.sym("U", m, N)
        Z = ca.SX.sym("Z", p, 0 if condensed else N)
        eps_s = ca.SX.sym("eps_s")   # the tail's slack (steps 2..N)
        eps = ca.SX.sym("eps_0")     # the first step's own
        w = ca.vertcat(ca.vec(U), ca.vec(Z), eps_s, eps)

        x_meas = ca.SX.sym("x", model.n_x_)  # the measured state
        ubar = ca.SX.sym("ubar", m, N)       # the previous plan's inputs, shifted one step
        ref = ca.SX.sym("ref", 2, N)
        u_prev = ca.SX.sym("u_prev", m)
        delta = ca.SX.sym("delta", N)
        # the obstacle slots, filled every step: per kind the shapes' parameters, their
        # translations per step (the predicted motion) and their region radii per step
        groups = [(g, ca.SX.sym(f"{g.kind.shape}_params", g.kind.param_count(g.size), g.count),
                   ca.SX.sym(f"{g.kind.shape}_moves", 2 * g.count, N),
                   ca.SX.sym(f"{g.kind.shape}_radii", g.count, N)) for g in slots]
        params = [x_meas, ubar, ref, u_prev, delta] + [q for _, f, t, r in groups for q in (f, t, r)]
        # lift the measurement and roll the shifted plan out from it: z_0..z_N (Algorithm 1, l. 7)
        z0 = fns["lift"](x_meas)
        zbar = ca.horzcat(z0, F.mapaccum(N)(z0, ubar))
        self.rollout = ca.Function("rollout", [x_meas, ubar], [zbar])

        # the readout of the lifted state: the positions, then the states with limits
        lo_x, hi_x = limit_bounds(system, settings)
        limited = np.flatnonzero(np.isfinite(lo_x) | np.isfinite(hi_x))
        # a footprint whose discs turn with the robot reads its heading last
        heading = [] if offsets is None else [system.heading_index]
        nr = 2 + len(limited) + len(heading)
        Cp = ca.DM(np.asarray(model.C_)[list(system.position_indices) + limited.tolist() + heading])
        self._lin, self._lift, self._Cp, self.n_read = lin, fns["lift"], Cp, nr
        # the plan's positions [p_1 .. p_N] and the shifted plan's [pbar_1 .. pbar_N] as symbols:
        # the cost and the safety rows are written once in them (``_positions_cost_safety``),
        # then given the positions of the lifted model's rollout
        P = ca.SX.sym("pos", nr, N)
        Pbar = ca.SX.sym("pbar", nr, N)
        # the inputs in units of their half ranges (the cost's normalisation)
        unit = ca.DM(2.0 / (np.asarray(system.u_upper, float) - np.asarray(system.u_lower, float)))
        pose = [0, 1] if offsets is None else [0, 1, nr - 1]   # the safety rows' arguments
        res, safe = self._positions_cost_safety(P[pose, :], Pbar[pose, :], ca.mtimes(ca.diag(unit), U),
                                                 ca.mtimes(ca.diag(unit), ubar),
                                                 eps_s, eps, ref, unit * u_prev, delta, groups,
                                                 workspace, radius, settings, constraint, offsets)
        safe = ca.vertcat(safe, self._state_limit_rows(P[2:2 + len(limited), :], eps_s, eps, lo_x[limited],
                                                       hi_x[limited]),
                          self._input_rate_rows(U, u_prev, system.input_rate_bounds()))
        self._P_sym, self._Pbar_sym, self._res_sym, self._safe_sym = P, Pbar, res, safe
        dyn, pos = [], []
        z_prev = z0
        for k in range(N):
            fk, Ak, Bk = lin(zbar[:, k], ubar[:, k])
            dk = fk - ca.mtimes(Ak, zbar[:, k]) - ca.mtimes(Bk, ubar[:, k])
            z_next = ca.mtimes(Ak, z_prev) + ca.mtimes(Bk, U[:, k]) + dk
            if condensed:
                z_prev = z_next
            else:
                dyn.append(Z[:, k] - z_next)
                z_prev = Z[:, k]
            pos.append(ca.mtimes(Cp, z_prev))
        positions = ca.horzcat(*pos)
        self.residuals, self.g_safe = ca.substitute([res, safe], [P, Pbar],
                                                     [positions, ca.mtimes(Cp, zbar[:, 1:])])
        self.linear = ca.vertcat(ca.DM.zeros(m * N + Z.numel()), ca.DM.ones(2) * s.slack_linear)
        J = ca.sumsqr(self.residuals) + ca.dot(self.linear, w)
        self.g_dyn = ca.vertcat(*dyn) if dyn else ca.SX(0, 1)
        self.w, self.J = w, J
        self.theta = ca.vertcat(*[ca.vec(q) for q in params])
        self.n_w = int(w.numel())
        self.n_theta = int(self.theta.numel())
        self.positions = ca.vec(positions[:2, :])  # [p_1; ...; p_N]
        self.plan = ca.Function("plan", [w, self.theta], [self.positions])
        nz = Z.numel()
        lo_u, hi_u = np.tile(system.u_lower, N), np.tile(system.u_upper, N)
        self.terminal_input = terminal_input(system, settings)
        if self.terminal_input is not None:  # the plan ends at rest: its last input is the stop input
            lo_u[-m:] = hi_u[-m:] = self.terminal_input
        # the slacks' bounds 0 <= eps <= eps_max
        self.lbw = np.concatenate([lo_u, np.full(nz, -np.inf), np.zeros(2)])
        self.ubw = np.concatenate([hi_u, np.full(nz, np.inf), np.full(2, s.slack_max)])
        self._qp: Optional[QPStructure] = None
        self._solvers: dict = {}

    @staticmethod
    def _positions_cost_safety(P, Pbar, U, Ubar, eps_s, eps, ref, u_prev, delta, groups, workspace,
                               radius, settings, constraint, offsets=None):
        """The weighted residuals of the cost (J = ||res||^2 + lin'w) and the safety rows
        h + e_k - Delta_k - R_jk (>= 0), e_k the step's slack (``_step_slacks``), in the positions P = [p_1 .. p_N] and the
        shifted plan's Pbar (the half-spaces' expansion points); ``U``, ``Ubar`` (the inputs
        linearised along: the proximal term) and ``u_prev`` are the inputs in units of their half ranges, the positions are divided by the length scale here;
        ``groups``: (slot group, its parameters (n, count), its translations (2 count, N), its
        region radii (count, N)) symbols.

        ``offsets`` (a footprint's turning discs, ``kcpmpc.world.footprint``): P and Pbar are
        poses (x, y, heading) and each obstacle's (and the box's) rows are written per disc, at
        its centre c_i = p + a_i (cos th, sin th) (``disc_centres``), ``radius`` the discs'; the
        half-space form is then the same function's first-order expansion in the pose at the
        shifted plan's pose (in the heading too, where it is no longer a lower bound: the
        centre's error is about a_i dth^2 / 2 for a heading change dth between plans)."""
        s, N, m = settings, P.shape[1], U.shape[0]
        R = np.broadcast_to(np.asarray(s.input_weight, dtype=float), (m,))
        Rd = np.broadcast_to(np.asarray(s.rate_weight, dtype=float), (m,))
        Rp = np.broadcast_to(np.asarray(s.proximal_weight, dtype=float), (m,))
        res = []
        for k in range(N):
            wk = s.terminal_weight if k == N - 1 else s.position_weight
            res += [np.sqrt(wk) / s.length_scale * (P[:2, k] - ref[:, k]), np.sqrt(R) * U[:, k],
                    np.sqrt(Rd) * (U[:, k] - (u_prev if k == 0 else U[:, k - 1]))]
            if np.any(Rp > 0):  # the proximal term on the step from the plan linearised along
                res.append(np.sqrt(Rp) * (U[:, k] - Ubar[:, k]))
        res.append(np.sqrt(s.slack_quadratic) * ca.vertcat(eps_s, eps))

        # the safety function: exact (nonlinear) or its expansion at the shifted plan (half-space);
        # the only place where the two forms differ
        ps = ca.SX.sym("p", P.shape[0])
        centres = [ps] if offsets is None else disc_centres(ps[:2], ca.vertcat(ca.cos(ps[2]), ca.sin(ps[2])),
                                                            offsets)
        pad = ca.DM.zeros(P.shape[0] - 2)   # a translation moves the position, not the heading
        shapes = []
        for g, params, moves, radii in groups:
            fs = ca.SX.sym("f", params.shape[0])
            dist = g.distance()
            h = ca.vertcat(*[dist(c, fs) for c in centres]) - radius
            fn = ca.Function(f"h_{g.kind.shape}", [ps, fs], [h, ca.jacobian(h, ps)])
            shapes.append((fn, params, moves, radii))
        box = None
        if workspace is not None and offsets is not None:  # a box per disc: linear in its centre
            Aw, cw = workspace.halfspaces(radius)
            hw = ca.vertcat(*[ca.mtimes(ca.DM(Aw), c) + ca.DM(cw) for c in centres])
            box = ca.Function("h_box", [ps], [hw, ca.jacobian(hw, ps)])
        safety, slack = [], _step_slacks(eps_s, eps, N)
        for k in range(N):
            pk, pbar = P[:, k], Pbar[:, k]
            hk = []
            for h, params, moves, radii in shapes:
                for j in range(params.shape[1]):
                    shift = ca.vertcat(moves[2 * j:2 * j + 2, k], pad)
                    if constraint == "nonlinear":
                        hk.append(h(pk - shift, params[:, j])[0] - radii[j, k])
                    else:
                        h0, jac = h(pbar - shift, params[:, j])
                        hk.append(h0 + ca.mtimes(jac, pk - pbar) - radii[j, k])
            if box is not None:
                hk.append(box(pk)[0] if constraint == "nonlinear" else
                          box(pbar)[0] + ca.mtimes(box(pbar)[1], pk - pbar))
            elif workspace is not None:  # a box: exact and linear in both forms
                Aw, cw = workspace.halfspaces(radius)
                hk.append(ca.mtimes(ca.DM(Aw), pk) + ca.DM(cw))
            safety.append((ca.vertcat(*hk) if hk else ca.SX(0, 1)) + slack[k] - delta[k])
        return ca.vertcat(*res), ca.vertcat(*safety)

    @staticmethod
    def _state_limit_rows(X, eps_s, eps, lower, upper):
        """The soft state limits on the predicted states X = [x_1 .. x_N] (the limited
        components, C z_k, linear in the lifted states: the same rows in the QP and the NLP):
        upper_i - x_ik + e_k >= 0 and x_ik - lower_i + e_k >= 0 (``_step_slacks``) for each
        finite bound, softened by the obstacles' slacks (their exact L1 penalty keeps them zero
        whenever the limits can be kept; a slack is then in the state's units)."""
        rows, slack = [], _step_slacks(eps_s, eps, X.shape[1])
        for k in range(X.shape[1]):
            for i in range(X.shape[0]):
                if np.isfinite(upper[i]):
                    rows.append(upper[i] - X[i, k] + slack[k])
                if np.isfinite(lower[i]):
                    rows.append(X[i, k] - lower[i] + slack[k])
        return ca.vertcat(*rows) if rows else ca.SX(0, 1)

    @staticmethod
    def _input_rate_rows(U, u_prev, step):
        """The input-rate limits over the horizon, hard: step_i - (u_ik - u_i,k-1) >= 0 and
        (u_ik - u_i,k-1) + step_i >= 0 for every input with a finite largest change per step
        (``System.input_rate_bounds``), u_-1 the input applied last (linear in the inputs and the
        parameters: the same rows in the QP and the NLP). They are always feasible together with
        the input bounds, which the applied input keeps."""
        rows = []
        for k in range(U.shape[1]):
            du = U[:, k] - (u_prev if k == 0 else U[:, k - 1])
            for i in np.flatnonzero(np.isfinite(step)):
                rows += [step[i] - du[i], du[i] + step[i]]
        return ca.vertcat(*rows) if rows else ca.SX(0, 1)

    def qp_data(self) -> QPStructure:
        """The QP's sparse data from the expressions (exact: the problem is quadratic in w with
        the half-space safety function), as one function of theta, with the bounds as identity
        rows. Derived once per problem (the sparse form's Jacobians cost seconds); its arrays are
        read-only."""
        if self._qp is None:
            self._qp = self._derive_qp()
        return self._qp

    def _derive_qp(self) -> QPStructure:
        n = self.n_w
        lbw, ubw, w = self.lbw, self.ubw, self.w
        bounded = np.flatnonzero(np.isfinite(lbw) | np.isfinite(ubw))
        if self.condensed:
            condense, assemble, P_varies = self._condensed_data(bounded)
        else:
            g = ca.vertcat(self.g_dyn, self.g_safe, w[bounded.tolist()])
            Ajac = ca.jacobian(g, w)
            # J = ||r||^2 + lin'w with r = Jr w + r0: P = 2 Jr'Jr, q = 2 Jr'r0 + lin; cheaper
            # than CasADi's Hessian
            zero = ca.DM.zeros(n)
            Jr = ca.jacobian(self.residuals, w)
            r0 = ca.substitute(self.residuals, w, zero)
            P = ca.triu(2 * ca.mtimes(Jr.T, Jr))
            q = 2 * ca.mtimes(Jr.T, r0) + self.linear
            g0 = ca.substitute(g, w, zero)
            # the plan's positions are affine in w too: read out of the solution as G w + g
            G = ca.densify(ca.jacobian(self.positions, w))
            g_plan = ca.substitute(self.positions, w, zero)
            condense, assemble = None, ca.Function("qp_data", [self.theta], [q, Ajac, -g0, P, G, g_plan],
                                                   ["theta"], ["q", "A", "minus_g0", "P", "G", "g"])
            P_varies = ca.depends_on(P, self.theta)
        nd, ns = int(self.g_dyn.numel()), int(self.g_safe.numel())
        lo = np.concatenate([np.zeros(nd), np.zeros(ns), lbw[bounded]])
        hi = np.concatenate([np.zeros(nd), np.full(ns, np.inf), ubw[bounded]])
        lo.flags.writeable = hi.flags.writeable = False
        return QPStructure(condense, assemble, lo, hi, nd, ns, bool(P_varies))

    def _condensed_data(self, bounded: np.ndarray) -> Tuple[ca.Function, ca.Function, bool]:
        """The condensed QP's data as (condense, assemble, P varies), built from the structure
        rather than by differentiating the rolled-out expressions (the same numbers, to rounding;
        the test suite checks them against those Jacobians).

        The positions are affine in the inputs: p = pbar + G (vec U - vec ubar), pbar = C_p zbar
        the shifted plan's, with the blocks G_kj = C_p A_k ... A_{j+1} B_j (j <= k) of the model
        linearised along it (the condensing of Borrelli, Bemporad and Morari 2017, sec. 8.2), taken
        backward from C_p (2 x p rows, half the products of the forward recursion). The cost's
        residuals and the safety rows are affine in (p, w) (``_positions_cost_safety``), their
        coefficients in p functions of theta and pbar only; composed with p = G w + g they give
        P = 2 Jr'Jr, q, A and g0.

        ``condense`` (theta -> the inputs' blocks of G, zbar_1..zbar_N) is an MX graph: the
        rollout and the Jacobians one ``mapaccum`` loop, the condensing one small function called
        N (N + 1) / 2 times; ``assemble`` (theta, G's blocks, zbar -> q, A, minus_g0, P, G, g) is
        straight-line. Compiled at -O1 (with DAQP's layout, dynamic_sequence, N = 10), the step's
        data costs 0.020 ms hot and 0.044 ms with cold caches and builds in 3 s, against 0.022
        and 0.102 ms and 7 s for the whole problem inlined (790 kB of code, which must come from
        memory at every step)."""
        N, m, p, n, nx = self.N, self.m, self.p, self.n_w, int(self.rollout.nnz_in(0))
        w, vecP, vecPbar = self.w, ca.vec(self._P_sym), ca.vec(self._Pbar_sym)
        zero_pw = [ca.DM.zeros(vecP.shape), ca.DM.zeros(n)]
        # the cost and the safety rows: coefficients of p (theta and pbar) and of w (constant)
        Jr_P, Jr_w = (ca.evalf(ca.jacobian(self._res_sym, v)) for v in (vecP, w))
        Js_w = ca.evalf(ca.jacobian(self._safe_sym, w))
        r0, s0 = ca.substitute([self._res_sym, self._safe_sym], [vecP, w], zero_pw)
        local = ca.Function("qp_local", [self.theta, vecPbar],
                            [ca.jacobian(self._safe_sym, vecP), s0, r0])

        theta = ca.MX.sym("theta", self.n_theta)
        x, ubar = theta[:nx], ca.reshape(theta[nx:nx + m * N], m, N)
        Zbar, A_all, B_all = self._lin.mapaccum(N)(self._lift(x), ubar)  # z_1..z_N, A_k, B_k
        nr = self.n_read
        R, Bp = ca.SX.sym("R", nr, p), self._lin.sparsity_out(2)
        A_s, B_s = ca.SX.sym("A", self._lin.sparsity_out(1)), ca.SX.sym("B", Bp)
        back = ca.Function("qp_back", [R, A_s, B_s], [ca.mtimes(R, B_s), ca.mtimes(R, A_s)])
        blocks = [[ca.MX(nr, m) for _ in range(N)] for _ in range(N)]
        for k in range(N):
            Rk = ca.MX(self._Cp)
            for j in range(k, -1, -1):
                blocks[k][j], Rk = back(Rk, A_all[:, j * p:(j + 1) * p], B_all[:, j * m:(j + 1) * m])
        GU = ca.blockcat(blocks)
        condense = ca.Function("qp_condense", [theta], [GU, Zbar], ["theta"], ["G_U", "zbar"])

        th, Gs, Zs = ca.SX.sym("theta", self.n_theta), ca.SX.sym("G_U", GU.sparsity()), ca.SX.sym("zbar", Zbar.shape)
        G = ca.horzcat(Gs, ca.SX(nr * N, n - m * N))
        pbar = ca.vec(ca.mtimes(self._Cp, Zs))
        g = pbar - ca.mtimes(Gs, th[nx:nx + m * N])
        Js_P, s0, r0 = local(th, pbar)
        Jr = ca.mtimes(Jr_P, G) + Jr_w
        P = ca.triu(2 * ca.mtimes(Jr.T, Jr))
        q = 2 * ca.mtimes(Jr.T, ca.mtimes(Jr_P, g) + r0) + self.linear
        rest = ca.evalf(ca.jacobian(w[bounded.tolist()], w))
        A = ca.vertcat(ca.mtimes(Js_P, G) + Js_w, rest)
        minus_g0 = ca.vertcat(-(ca.mtimes(Js_P, g) + s0), ca.DM.zeros(rest.shape[0]))
        plan = [k * nr + j for k in range(N) for j in (0, 1)]  # the positions among the readout
        assemble = ca.Function("qp_assemble", [th, Gs, Zs],
                               [q, A, minus_g0, P, ca.densify(G[plan, :]), g[plan]],
                               ["theta", "G_U", "zbar"], ["q", "A", "minus_g0", "P", "G", "g"])
        # P varies when it depends on theta or zbar, or on G and G on theta (not: a linear model)
        varies = ca.depends_on(P, ca.vertcat(th, ca.vec(Zs))) or (
            ca.depends_on(P, ca.vec(Gs)) and ca.depends_on(GU, theta))
        return condense, assemble, varies

    def nlp(self):
        """(problem dict for ``nlpsol``, lbg, ubg, lbw, ubw)."""
        g = ca.vertcat(self.g_dyn, self.g_safe)
        nd, ns = int(self.g_dyn.numel()), int(self.g_safe.numel())
        lbg = np.concatenate([np.zeros(nd), np.zeros(ns)])
        ubg = np.concatenate([np.zeros(nd), np.full(ns, np.inf)])
        return {"x": self.w, "p": self.theta, "f": self.J, "g": g}, lbg, ubg, self.lbw, self.ubw

    def nlp_solver(self, opts: dict) -> ca.Function:
        """IPOPT (``nlpsol``) on ``nlp()``'s problem with ``opts``, created once per problem and
        options (a second or more each); the Function keeps no state between calls."""
        key = repr(sorted(opts.items()))
        if key not in self._solvers:
            self._solvers[key] = ca.nlpsol("mpc_nlp", "ipopt", self.nlp()[0], opts)
        return self._solvers[key]


def terminal_input(system, settings) -> Optional[np.ndarray]:
    """The plan's last input under ``MPCSettings.terminal`` (None: no terminal condition): the
    system's stop input (``System.stop_input``) where it does not depend on the state (velocity
    inputs: body, wheel or rim speeds, a steering angle), so every plan ends at rest and the
    previous plan shifted by one step, its stop input repeated, stays at rest at its last
    position: for static obstacles and an exact model that shifted plan keeps every row the
    previous plan kept (Mayne et al. 2000, the terminal set of equilibria; the half-spaces taken
    at it are tight, so they hold too), and the problem stays feasible from step to step. A
    system whose stop input depends on its state (an acceleration input: ``KinematicBicycle``)
    gets none (its braking is the fallback's). The stop input must be reachable within the
    input and rate limits over the horizon (``kcpmpc.core.validation.check_terminal``)."""
    if not settings.terminal or system.state_dependent_stop:
        return None
    stop = np.asarray(system.stop_input(np.zeros(system.n_x)), dtype=float)
    check_terminal("terminal", stop, system.u_lower, system.u_upper, system.input_rate_bounds(),
                   settings.horizon, list(system.input_names))
    return stop


def _turning_offsets(system, footprint: Optional[Footprint]) -> Optional[np.ndarray]:
    """The offsets of a footprint's discs that turn with the robot (None: a disc about the state
    point, the safety rows in the position alone); a turning footprint needs the system's
    heading (``System.heading_index``)."""
    if footprint is None or not footprint.turns:
        return None
    if system.heading_index is None:
        raise ValueError(f"footprint: the discs of a {footprint.length:g} x {footprint.width:g} m body "
                         f"turn with the robot, but {system.name} declares no heading_index")
    return footprint.offsets


def limit_bounds(system, settings) -> Tuple[np.ndarray, np.ndarray]:
    """The state limits the MPC keeps: the system's declared ones (``System.state_bounds``)
    tightened on each side by ``settings.state_margins`` (the calibrated one-step error of each
    state), a limit whose margins would cross kept at its middle; a margin for a state that is
    not the system's raises ``ValueError`` naming it."""
    lower, upper = system.state_bounds()
    for i, margin in named_limits("state_margins", dict(settings.state_margins), system, "state",
                                  "margin", lambda path, m: m).items():
        lo, hi = lower[i] + margin, upper[i] - margin
        if lo > hi:
            lo = hi = (lower[i] + upper[i]) / 2
        lower[i], upper[i] = lo, hi
    return lower, upper


def _fingerprint(model, system, slots, workspace, radius, settings, constraint, condensed,
                 footprint=None) -> Optional[str]:
    """A digest of everything ``MPCProblem`` reads: the model's CasADi lift and step (serialised:
    their structure and every number in them), its position readout, the system's input bounds,
    the slots, the workspace's half-spaces, the radius, the problem's settings and its form. None
    when a function cannot be serialised (a callback, say): such a problem is not shared."""
    fns = model.casadi_functions()
    try:
        parts = [fns["lift"].serialize(), fns["step"].serialize()]
    except RuntimeError:
        return None
    h = hashlib.sha256()
    for part in parts:
        h.update(part.encode())
    arrays = [np.asarray(model.C_, float)[list(system.position_indices)], np.asarray(system.u_lower, float),
              np.asarray(system.u_upper, float), *limit_bounds(system, settings), np.asarray(model.C_, float),
              system.input_rate_bounds()]
    arrays += list(workspace.halfspaces(radius)) if workspace is not None else []
    arrays += [np.asarray(getattr(settings, k), float) for k in PROBLEM_SETTINGS]
    for a in arrays:
        h.update(repr(a.shape).encode() + np.ascontiguousarray(a, dtype=float).tobytes())
    for g in slots:  # each kind by its distance function's structure and numbers
        h.update(repr((g.kind.shape, int(g.count), int(g.size))).encode() + g.distance().serialize().encode())
    h.update(repr((float(radius), constraint, bool(condensed), workspace is None)).encode())
    h.update(repr(None if footprint is None else footprint.to_dict()).encode())
    return h.hexdigest()


def shared_problem(model, system, slots: Sequence[SlotGroup], workspace: Optional[Workspace],
                   radius: float, settings, constraint: str, condensed: bool,
                   footprint: Optional[Footprint] = None) -> MPCProblem:
    """``MPCProblem(...)`` built once per process for equal arguments (see ``_fingerprint``): the
    calibration's closed-loop runs, a sweep's runs and repeated ``MPC`` objects of one model and
    task share the expressions and the QP data function instead of rebuilding them (seconds each).
    The problem holds no per-run state."""
    key = _fingerprint(model, system, slots, workspace, radius, settings, constraint, condensed, footprint)
    problem = _SHARED.pop(key, None) if key is not None else None
    if problem is None:
        problem = MPCProblem(model, system, slots, workspace, radius, settings, constraint, condensed,
                             footprint)
    if key is not None:
        _SHARED[key] = problem
        while len(_SHARED) > SHARED_PROBLEMS:
            _SHARED.popitem(last=False)
    return problem
