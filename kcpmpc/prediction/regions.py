"""Conformal regions of the other agents' predicted positions, per horizon step.

The nonconformity score of a prediction at step k is its error s_k = ||p_{t+k} - p_hat_{t+k|t}||
on tracks held out from fitting the predictor (split conformal prediction; Lindemann et al. 2023,
"Safe planning in dynamic environments using conformal prediction", RA-L). The region of an agent
at step k is the disc of radius R_k about its predicted position, and the MPC's constraint for
obstacle j at step k is tightened to h_j + slack >= Delta_k + R_jk.

Joint coverage over the horizon, P(s_k <= R_k for every k = 1..N) >= 1 - alpha, is what keeps a
whole plan safe. ``ObstacleRegions`` takes it by the union bound by default (``method="union"``):
R_k is the split quantile of the step-k scores at alpha / N, with the exact ranks of
``kcpmpc.safety.HorizonCalibrator``. Why the union bound rather than Lindemann et al.'s normalised
single score max_k s_k / sigma_k: that one is exactly valid only with normalisers sigma_k chosen
independently of the calibration scores (a third data split), and with sigma_k = 1 it gives every
step the largest step's radius; the union bound needs no normalisers, is exact for any data, and
lets each step's radius grow with that step's error (small at k = 1, where the plan is most
constrained). Its price is conservatism (at most alpha / N per step). ``method="max"`` (with fixed
``scales``) gives the normalised score when it is wanted.

``LaggedACI`` adapts the per-step levels online when the crowd differs from the calibration:
adaptive conformal inference (Gibbs & Candes 2021) for k-step-ahead errors, each observed k steps
after its region was issued (Dixit et al. 2023, "Adaptive conformal prediction for motion planning
among dynamic agents", L4DC): alpha_k <- alpha_k + gamma (alpha / N - err_k), err_k the fraction of
agents whose position now lies outside the step-k region issued k steps ago. ``AgentForecaster``
is what a controller runs every step: it keeps each obstacle's track, asks the predictor, issues
the regions and measures their coverage.
"""
from __future__ import annotations

import math
from functools import cached_property
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
from sklearn.base import BaseEstimator, clone

from ..core import check_is_fitted, check_number
from ..core import names
from ..core.archive import ModelArchive
from ..models import load_estimator, register_model_class, save_estimator
from ..safety import HorizonCalibrator, split_quantile
from .predictors import check_tracks, make_predictor, track_windows

__all__ = ["ObstacleRegions", "LaggedACI", "AgentForecaster", "save_regions", "load_regions",
           "prediction_scores", "track_ids", "PerceivedRun", "perceived_scores", "MATCH_GATE",
           "DEFAULT_ACI_GAMMA"]

#: ``LaggedACI``'s step size by default (``kcpmpc run --obstacle-aci`` without a value; defined in
#: ``kcpmpc.core.names`` for the parser): Gibbs & Candes 2021's choice; benchmarks/prediction.py's
#: ``aci`` part measures the coverage of the step sizes around it under a shifted crowd
DEFAULT_ACI_GAMMA = names.DEFAULT_ACI_GAMMA
MATCH_GATE = 1.0   # metres beyond a true agent's radius within which a perceived track is matched to it


def prediction_scores(predictor: Any, tracks: Sequence[np.ndarray], horizon: int
                      ) -> Tuple[np.ndarray, np.ndarray]:
    """The nonconformity scores (n, horizon) of a fitted ``Predictor`` on ``tracks``: the error
    ||p_{t+k} - p_hat_{t+k|t}|| at each step k of every (history, future) window
    (``track_windows``), and the track of each row (n,). The windows include those of each
    track's start with padded histories (``padded=True``): an ``AgentForecaster`` issues regions
    from a track's second position on, so the scores must be drawn the same way for a region
    issued there to be exchangeable with them."""
    H, F, groups = track_windows(tracks, int(predictor.window_), horizon, padded=True)
    P = predictor.predict(H, horizon)
    return np.hypot(*(F - P).transpose(2, 0, 1)), groups


class PerceivedRun:
    """One recorded run of a perception layer beside the truth: ``perceived[t]`` the obstacles
    the perception gave at step t (each with its ``track_id``; one without, a wall, is not a
    track), ``centres`` (T, M, 2) and ``radii`` (M,) the true agents' bounding discs at each step
    (one list in a fixed order), ``robot`` (T, 2) the robot's position. ``tracks`` are the perceived tracks: per track id, the step it
    was born, its reference points (L, 2) and its outline at each of those steps (computed once)."""

    def __init__(self, perceived: Sequence[Sequence[Any]], centres: Any, radii: Any, robot: Any):
        self.perceived = [list(p) for p in perceived]
        self.robot = np.asarray(robot, dtype=float)
        self.centres = np.asarray(centres, dtype=float)
        self.radii = np.asarray(radii, dtype=float).reshape(-1)
        T = len(self.perceived)
        if T < 2 or self.centres.shape != (T, len(self.radii), 2) or self.robot.shape != (T, 2):
            raise ValueError(f"perceived run: needs true centres (T, M, 2), radii (M,) and robot positions "
                             f"(T, 2) for its {T} steps (>= 2), got {self.centres.shape}, {self.radii.shape} "
                             f"and {self.robot.shape}")

    @cached_property
    def tracks(self) -> List[Tuple[int, np.ndarray, List[Any]]]:
        """(birth step, reference points (L, 2), outlines) of every perceived track, in order of
        birth (a track id is one track: the perception never reuses an id)."""
        seen: Dict[int, Tuple[int, List[np.ndarray], List[Any]]] = {}
        for t, obs in enumerate(self.perceived):
            for o in obs:
                k = getattr(o, "track_id", None)
                if k is None:
                    continue
                start, points, outlines = seen.setdefault(int(k), (t, [], []))
                if start + len(points) == t:   # contiguous (a track is given at every step it lives)
                    points.append(np.asarray(o.reference_point, dtype=float))
                    outlines.append(o)
        return [(s, np.array(p), o) for s, p, o in seen.values()]


def perceived_scores(predictor: Any, runs: Sequence[PerceivedRun], horizon: int,
                     selected: Optional[Sequence[Tuple[int, int]]] = None,
                     gate: float = MATCH_GATE) -> Tuple[np.ndarray, np.ndarray]:
    """The nonconformity scores (n, horizon) of a fitted ``Predictor`` on perceived tracks
    against the truth, and the track of each row (n,): what a region about a perceived track's
    prediction must add for the MPC's tightened constraint to keep the robot off the true agent.

    A window is issued at every step t >= 1 of a perceived track (its history padded from its
    birth, as ``AgentForecaster`` keeps it) with ``horizon`` true steps after it. Its track is
    matched to the true agent a with the nearest centre at t (none farther than ``gate`` beyond
    the agent's bounding radius r_a: a clutter track has no window). The MPC's obstacle at step k
    is the perceived outline O_t moved by p_hat_k - p_t (O_tk), and its constraint reads
    sd(x_k, O_tk) - r >= Delta_k + R_k (r the robot's radius); the robot is clear of the agent's
    bounding disc when ||x_k - c_a(t + k)|| - r_a - r >= 0. So R_k keeps it clear whenever it is
    at least the score

        s_k = max(0, sd(x_{t+k}, O_tk) - (||x_{t+k} - c_a(t + k)|| - r_a)),

    the clearance the perceived, predicted outline promises beyond the true one, at the robot's
    recorded position x_{t+k} (its closed-loop position standing in for the planned one). It
    holds the tracking error along the line of sight and the outline's misestimate on the side
    the robot sees (a lidar sees an agent's near side only; its far side never faces the robot).
    With a perfect outline (the agent's disc) s_k <= ||c_a(t + k) - p_hat_k||, the score of
    ``prediction_scores`` on true tracks. ``selected``: (run, track) index pairs to score
    (default all tracks of all runs)."""
    n = int(check_number("horizon", horizon, integer=True, at_least=1))
    W = int(predictor.window_)
    tracks = [r.tracks for r in runs]
    pairs = selected if selected is not None else [(i, j) for i, ts in enumerate(tracks) for j in range(len(ts))]
    hist, meta = [], []
    for g, (i, j) in enumerate(pairs):
        run, (start, points, outlines) = runs[i], tracks[i][j]
        t = np.arange(1, min(len(points), len(run.perceived) - n - start))
        if t.size == 0:
            continue
        d = np.hypot(*(run.centres[start + t] - points[t][:, None]).transpose(2, 0, 1))  # (n_t, M)
        a = np.argmin(d, axis=1)
        ok = d[np.arange(t.size), a] <= run.radii[a] + gate
        t, a = t[ok], a[ok]
        hist.append(points[np.maximum(t[:, None] - W + 1 + np.arange(W), 0)])
        meta += [(i, start + k, outlines[k], points[k], agent, g) for k, agent in zip(t.tolist(), a.tolist())]
    if not meta:
        raise ValueError(f"perceived tracks: none is matched to a true agent with {n} true steps after it")
    P = predictor.predict(np.concatenate(hist), n)                           # (windows, n, 2)
    ks = 1 + np.arange(n)
    scores = np.empty((len(meta), n))
    for w, (i, t_abs, outline, p_t, agent, _) in enumerate(meta):
        run = runs[i]
        x = run.robot[t_abs + ks]
        promised = outline.signed_distance(x - (P[w] - p_t))
        true = np.hypot(*(x - run.centres[t_abs + ks, agent]).T) - run.radii[agent]
        scores[w] = np.maximum(0.0, promised - true)
    return scores, np.array([m[-1] for m in meta])


class ObstacleRegions(BaseEstimator):
    """A predictor fitted on part of the recorded tracks and conformal regions per horizon step
    from the rest.

    ``predictor``: a ``Predictor`` (unfitted; cloned) or a registered name; ``horizon`` N;
    ``method``: ``"union"`` (default; see the module docstring) or ``"max"``; ``scales``: the
    normalisers of ``"max"`` (None: 1 at every step, or an array (N,)); ``calibration``: the
    fraction of tracks held out for the scores (whole tracks, so the scores' groups are agents);
    ``seed``: the split.

    Learned: ``predictor_``, ``scores_`` (n, N), ``groups_`` (n,), ``dt_``."""

    def __init__(self, predictor: Union[str, Any] = "cv", horizon: int = 10, method: str = "union",
                 scales: Any = None, calibration: float = 0.5, seed: int = 0):
        self.predictor = predictor
        self.horizon = horizon
        self.method = method
        self.scales = scales
        self.calibration = calibration
        self.seed = seed

    def _calibrator(self) -> HorizonCalibrator:
        return HorizonCalibrator(self.horizon, method=self.method, norm_indices=None,
                                 scales=self.scales, eps=0.0)

    def _split(self, tracks: Sequence[np.ndarray], dt: float) -> Tuple[np.ndarray, np.ndarray]:
        """Check the settings and the tracks, fit the predictor on one part of the tracks (by
        agent, ``seed``) and return the (calibration, fit) indices."""
        check_number("horizon", self.horizon, integer=True, at_least=1)
        frac = check_number("calibration", self.calibration, greater_than=0, less_than=1)
        check_number("seed", self.seed, integer=True)
        self._calibrator()  # method checked before any work
        if self.method not in ("union", "max"):
            raise ValueError(f"method: must be one of union, max, got {self.method!r}")
        tracks = check_tracks(tracks)
        if len(tracks) < 2:
            raise ValueError("tracks: need at least 2 tracks (one to fit, one to calibrate)")
        order = np.random.default_rng(int(self.seed)).permutation(len(tracks))
        n_cal = min(max(1, round(frac * len(tracks))), len(tracks) - 1)
        cal, fit = order[:n_cal], order[n_cal:]
        base = make_predictor(self.predictor) if isinstance(self.predictor, str) else clone(self.predictor)
        self.predictor_: Any = base.fit([tracks[i] for i in fit], dt)
        self.dt_ = float(dt)
        return cal, fit

    def fit(self, tracks: Sequence[np.ndarray], dt: float) -> "ObstacleRegions":
        """Split the tracks (by agent, ``seed``), fit the predictor on one part and score it on
        the other (``calibration`` of them, at least one)."""
        cal, _ = self._split(tracks, dt)
        scores, groups = prediction_scores(self.predictor_, [tracks[i] for i in cal], int(self.horizon))
        return self.fit_scores(scores, groups)

    def fit_perceived(self, runs: Sequence[PerceivedRun], dt: float) -> "ObstacleRegions":
        """Calibrate on a perception layer's tracks (``PerceivedRun``): the perceived tracks
        (of at least two positions) split by track as in ``fit``, the predictor fitted on one
        part's perceived positions, the scores of the other against the truth
        (``perceived_scores``: tracking error and outline estimate included)."""
        index = [(i, j) for i, r in enumerate(runs) for j, (_, p, _) in enumerate(r.tracks) if len(p) >= 2]
        if not index:
            raise ValueError("perceived runs: no perceived track of two or more positions")
        tracks = [runs[i].tracks[j][1] for i, j in index]
        cal, _ = self._split(tracks, dt)
        scores, groups = perceived_scores(self.predictor_, runs, int(self.horizon), [index[c] for c in cal])
        return self.fit_scores(scores, groups)

    def fit_scores(self, scores: Any, groups: Any = None) -> "ObstacleRegions":
        """Calibrate on precomputed scores (n, N) of the fitted ``predictor_``."""
        self._cal = self._calibrator().fit_scores(scores, groups)
        self.scores_, self.groups_ = self._cal.scores_, self._cal.groups_
        return self

    def radii(self, confidence: float) -> np.ndarray:
        """R_k (N,) at ``confidence`` = 1 - alpha for the whole horizon (zeros at 0; +inf when
        the scores are too few for the level)."""
        check_is_fitted(self, "scores_", name="ObstacleRegions")
        if not hasattr(self, "_cal"):  # loaded from a file: the calibrator rebuilt from the scores
            self.fit_scores(self.scores_, self.groups_)
        return self._cal.quantiles(confidence)

    def step_level(self, confidence: float) -> float:
        """The per-step miscoverage each region is calibrated at: alpha / N (union), alpha (max)."""
        alpha = 1.0 - float(confidence)
        return alpha / int(self.horizon) if self.method == "union" else alpha

    def predict(self, history: np.ndarray) -> np.ndarray:
        """The fitted predictor's positions (M, N, 2) from histories (M, W, 2)."""
        check_is_fitted(self, "predictor_", name="ObstacleRegions")
        return self.predictor_.predict(history, int(self.horizon))


register_model_class(ObstacleRegions)


class LaggedACI:
    """Online per-step regions (Gibbs & Candes 2021 with Dixit et al. 2023's lag).

    Step k keeps a level alpha_k (starting at ``alpha_step``, the calibrated per-step level) and
    its scores (the calibration column first, then the k-step errors observed, the most recent
    ``window``). Its radius is the split quantile of those scores at alpha_k
    (``kcpmpc.safety.split_quantile``, exact ranks); alpha_k <= 0 gives the largest score seen
    (a finite region for the MPC, where the unbounded set of ACI would stop the robot for good),
    alpha_k >= 1 the radius 0. ``update(k_errors, covered)`` takes, for each step k, the errors of
    the agents whose k-step prediction resolved now and whether each lay inside the region issued
    with it, and moves alpha_k by gamma (alpha_step - mean miss). Why not
    ``kcpmpc.safety.AdaptiveConformal``: it scores one error against the current quantile per
    update; here the k-step errors arrive k steps after their regions were issued, for many agents
    at once, and are judged against those regions."""

    def __init__(self, scores: np.ndarray, alpha_step: float, gamma: float, window: int = 2000):
        check_number("gamma", gamma, greater_than=0)
        self.alpha_step = check_number("alpha_step", alpha_step, greater_than=0, less_than=1)
        self.gamma = float(gamma)
        self.window = int(check_number("window", window, integer=True, at_least=1))
        s = np.asarray(scores, dtype=float)
        self.horizon = s.shape[1]
        self.scores = [list(s[-self.window:, k]) for k in range(self.horizon)]
        self.alphas = np.full(self.horizon, self.alpha_step)

    def radii(self) -> np.ndarray:
        """The current R_k (N,)."""
        out = np.empty(self.horizon)
        for k, a in enumerate(self.alphas):
            past = self.scores[k]
            if a >= 1:
                out[k] = 0.0
            elif a <= 0 or not past:
                out[k] = max(past, default=0.0)
            else:
                q = split_quantile(past, float(a))
                out[k] = q if math.isfinite(q) else max(past)
        return out

    def update(self, errors: Sequence[np.ndarray], covered: Sequence[np.ndarray]) -> None:
        """``errors[k]`` (m_k,) the k+1-step errors resolved now, ``covered[k]`` (m_k,) whether
        each lay inside its issued region; steps with none resolved are unchanged."""
        for k, (e, c) in enumerate(zip(errors, covered)):
            if len(e) == 0:
                continue
            self.alphas[k] += self.gamma * (self.alpha_step - float(np.mean(~np.asarray(c, bool))))
            past = self.scores[k]
            past.extend(float(v) for v in e)
            del past[:max(0, len(past) - self.window)]


class AgentForecaster:
    """A controller's view of the other agents: each obstacle's track, its predicted positions
    and region radii over the horizon, and the regions' observed coverage. ``horizon`` and ``dt``
    (the period of the calibration tracks) must be the controller's.

    ``observe(positions, ids)`` takes the obstacles' positions now (M, 2) and their track ids
    (M,) (the perception's: a history follows its id through reorderings, births and deaths of
    the others; a new id starts afresh, an id no longer given is forgotten; a negative id is an
    untracked obstacle, fresh at every observation; None: the index in the list is the id, for
    the truth's fixed list, and a different number of obstacles starts every track afresh) and
    returns (predicted positions (M, N, 2), radii (M, N)), in the order given. An obstacle gets a
    region only once its track has moved (more than ``still`` metres from where it began): a
    static obstacle keeps radius 0 and its place. ``confidence`` 1 - alpha of the regions
    (0: none); ``gamma``: the ``LaggedACI`` step size (None: the calibrated radii throughout).

    Coverage: at each observation the step-k prediction issued k steps ago is resolved for
    every agent; ``coverage()`` reports, per step, the fraction of resolved predictions whose true
    position lay within the issued radius, and the fraction of issued horizons covered at every
    step (what the union bound promises at 1 - alpha)."""

    def __init__(self, regions: ObstacleRegions, confidence: float = 0.0,
                 gamma: Optional[float] = None, still: float = 1e-6):
        check_is_fitted(regions, ["scores_", "predictor_", "dt_"], name="ObstacleRegions")
        self.regions = regions
        self.confidence = check_number("confidence", confidence, at_least=0, less_than=1)
        self.horizon = N = int(regions.horizon)
        self.dt = float(regions.dt_)
        self.window = int(regions.predictor_.window_)
        self.base = regions.radii(confidence) if confidence > 0 else np.zeros(N)
        if not np.all(np.isfinite(self.base)):
            raise ValueError(f"obstacle confidence {confidence}: too few calibration scores "
                             f"({len(regions.scores_)}) for finite regions")
        self.gamma = gamma
        self.still = float(still)
        self.reset()

    def reset(self) -> None:
        N = self.horizon
        self._hist: Any = None
        self._start: Any = None
        self._i = 0
        self._pos: Any = None
        self._rad: Any = None
        self._agent: Any = None
        self._hits: Any = None
        self._ids: Any = None
        self.resolved = np.zeros(N, dtype=int)
        self.inside = np.zeros(N, dtype=int)
        self.horizons = self.horizons_covered = 0
        self.aci = (None if self.gamma is None or self.confidence == 0 else
                    LaggedACI(self.regions.scores_, self.regions.step_level(self.confidence), self.gamma))

    def observe(self, positions: np.ndarray, ids: Optional[np.ndarray] = None
                ) -> Tuple[np.ndarray, np.ndarray]:
        now = np.asarray(positions, dtype=float).reshape(-1, 2)
        N, M = self.horizon, len(now)
        if ids is None:
            if self._ids is not None and len(self._ids) != M:
                self._hist = None  # the truth's list changed: every track afresh
            ids = np.arange(M)
        ids = np.asarray(ids, dtype=int).reshape(-1)
        if len(ids) != M:
            raise ValueError(f"ids: {len(ids)} track ids for {M} positions")
        if self._hist is not None and np.array_equal(ids, self._ids) and not np.any(ids < 0):
            self._hist[:, :-1] = self._hist[:, 1:]
            self._hist[:, -1] = now
        else:
            self._keep_rows(now, np.full(M, -1) if self._hist is None else self._rows(ids))
        self._ids = ids
        self._resolve(now)
        agent = np.hypot(*(now - self._start).T) > self.still
        radii = self.aci.radii() if self.aci is not None else self.base
        predicted = np.repeat(now[:, None], N, axis=1)
        if agent.any():
            predicted[agent] = self.regions.predict(self._hist[agent])
        R = np.where(agent[:, None], radii[None], 0.0)
        slot = self._i % N
        self._pos[slot], self._rad[slot], self._agent[slot] = predicted, R, agent
        self._hits[slot] = True
        self._i += 1
        return predicted, R

    def _rows(self, ids: np.ndarray) -> np.ndarray:
        """Each id's row in the last observation (-1: new, or untracked)."""
        known = {k: r for r, k in enumerate(self._ids.tolist()) if k >= 0}
        return np.array([known.get(k, -1) for k in ids.tolist()], dtype=int).reshape(-1)

    def _keep_rows(self, now: np.ndarray, old: np.ndarray) -> None:
        """The tracks of this observation: row i continues the last observation's row
        ``old[i]`` (its history shifted by ``now[i]``, its pending predictions kept) or, for -1,
        starts afresh at ``now[i]`` (no predictions pending)."""
        N, M, seen = self.horizon, len(now), old >= 0
        hist = np.repeat(now[:, None], self.window, axis=1)
        start = now.copy()
        pos, rad = np.zeros((N, M, N, 2)), np.zeros((N, M, N))
        agent, hits = np.zeros((N, M), dtype=bool), np.ones((N, M, N), dtype=bool)
        if seen.any():
            was = old[seen]
            hist[seen, :-1] = self._hist[was, 1:]
            start[seen] = self._start[was]
            pos[:, seen], rad[:, seen] = self._pos[:, was], self._rad[:, was]
            agent[:, seen], hits[:, seen] = self._agent[:, was], self._hits[:, was]
        self._hist, self._start, self._pos, self._rad, self._agent, self._hits = hist, start, pos, rad, agent, hits

    def _resolve(self, now: np.ndarray) -> None:
        """Score the predictions that resolve now: step k of the one issued k steps ago."""
        i, N = self._i, self.horizon
        ks = np.arange(1, min(i, N) + 1)
        if ks.size == 0:
            return
        slots = (i - ks) % N
        pred = self._pos[slots, :, ks - 1]                       # (K, M, 2)
        err = np.hypot(*(now[None] - pred).transpose(2, 0, 1))  # (K, M)
        hit = err <= self._rad[slots, :, ks - 1]
        agent = self._agent[slots]                               # (K, M)
        self._hits[slots, :, ks - 1] = hit
        self.resolved[ks - 1] += agent.sum(axis=1)
        self.inside[ks - 1] += (hit & agent).sum(axis=1)
        if ks[-1] == N:  # the horizon issued N steps ago is complete
            done = self._agent[slots[-1]]
            self.horizons += int(done.sum())
            self.horizons_covered += int((self._hits[slots[-1]].all(axis=1) & done).sum())
        if self.aci is not None:
            errors = [np.zeros(0)] * N
            covered = [np.zeros(0, bool)] * N
            for j, k in enumerate(ks):
                errors[k - 1], covered[k - 1] = err[j, agent[j]], hit[j, agent[j]]
            self.aci.update(errors, covered)

    def coverage(self) -> Dict[str, Any]:
        """The observed coverage so far: per step (None where nothing resolved), jointly over
        the horizon, and the counts."""
        per_step = [None if r == 0 else float(c) / float(r) for c, r in zip(self.inside, self.resolved)]
        return {"per_step": per_step, "resolved": self.resolved.tolist(),
                "joint": None if self.horizons == 0 else self.horizons_covered / self.horizons,
                "horizons": int(self.horizons)}


def track_ids(obstacles: Sequence[Any]) -> Optional[np.ndarray]:
    """The ``AgentForecaster.observe`` ids of measured obstacles: their ``track_id`` (-1 for one
    without, as a perception's untracked walls), or None when none has one (the truth's list:
    the index is the id)."""
    ids = [getattr(o, "track_id", None) for o in obstacles]
    if all(i is None for i in ids):
        return None
    return np.array([-1 if i is None else int(i) for i in ids], dtype=int)


def save_regions(regions: ObstacleRegions, path: Union[str, Path], extra: Optional[dict] = None) -> None:
    """Write fitted ``ObstacleRegions`` (the predictor and its scores) to a model file, data
    only (``kcpmpc.models.save_estimator``), atomically."""
    check_is_fitted(regions, "scores_", name="ObstacleRegions")
    save_estimator(regions, path, extra)


def load_regions(path: Union[str, Path], archive: Optional[ModelArchive] = None) -> Tuple[ObstacleRegions, dict]:
    """Read a file of ``save_regions``: (regions, extra); a file that is not one, or whose
    predictor does not predict finite positions of the right shape at a probe, is a one-line
    ``ValueError`` naming the file. ``archive``: the file's ``kcpmpc.core.archive.read_model_archive``,
    if already read."""
    est, extra = load_estimator(path, archive)
    if not isinstance(est, ObstacleRegions):
        raise ValueError(f"{path}: holds a {type(est).__name__}, not obstacle regions")
    try:
        scores = np.asarray(est.scores_, dtype=float)
        window = int(est.predictor_.window_)
        probe = np.linspace(0.0, 0.1 * window, 2 * window).reshape(1, window, 2)
        out = np.asarray(est.predict(probe), dtype=float)
        est.fit_scores(scores, getattr(est, "groups_", None))
        ok = out.shape == (1, int(est.horizon), 2) and bool(np.all(np.isfinite(out)))
    except Exception as exc:  # a stored predictor that does not evaluate
        raise ValueError(f"{path}: the stored obstacle regions do not evaluate "
                         f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
    if not ok:
        raise ValueError(f"{path}: the stored predictor's positions are not finite (1, N, 2)")
    return est, extra
