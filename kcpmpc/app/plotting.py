"""Figures of the paper from closed-loop runs (``kcpmpc.loop.closedloop.RunResult``).

Every function takes results and returns a matplotlib ``Figure`` built with the object API
(no pyplot state, nothing shown); the CLI saves them. Functions that draw one panel take an
optional ``ax`` and then draw into it and return its figure.

- ``plot_trajectory``: Fig. 2, a run with its targets and the moving obstacles drawn at several
  times, more opaque later.
- ``plot_clearance``: Fig. 3, the true minimum distance to the obstacles over time for several
  confidence levels, with the margin Delta of each and the collision intervals shaded.
- ``plot_rg_vs_soft``: Fig. 4, reference generator against soft constraints only: trajectories,
  and distance over time with the slack-active intervals shaded.
- ``animate_run``: an animated GIF of one run (robot, moving obstacles, MPC plan, waypoint).
- ``plot_timing``: per-step solve times of the QP and the NLP (the timing benchmark).
- ``plot_regions``: one control step among other agents: each obstacle's predicted positions over
  the horizon with its conformal region discs (``kcpmpc.prediction``), and the robot's plan.
"""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np
from matplotlib import colormaps, patches
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from ..core import atomic_path

__all__ = ["plot_trajectory", "plot_clearance", "plot_rg_vs_soft", "animate_run", "plot_timing", "outcome",
           "plot_regions"]

TIME_CMAP = "viridis"    # the colour of a moving obstacle's snapshot by its time (Fig. 2)
SNAPSHOT_ALPHA = 0.45    # opacity of the obstacles' snapshots
STATIC_COLOR = "0.45"    # static obstacles
MARGIN_COLOR = "tab:red"  # the outline of an obstacle grown by Delta
ZOOM_FRACTION = 0.02     # Delta under this fraction of the workspace's size: a zoom inset
# dash patterns of the margins Delta in the clearance figure, one per run, so that close margins
# in similar colours stay apart
DELTA_DASHES = [(0, (6, 2)), (0, (2, 2)), (0, (7, 2, 1, 2)), (0, (1, 3))]
STALL_FACTOR = 1.5   # a run that did not finish and ran longer than this many times the longest
                     # finished one is cut off the time axis (its length is written instead)
OBSTACLE_COLOR = "0.35"
LABEL_GAP = 0.05          # the clearance figure's Delta labels at least this far apart (axes fraction)


# -- small helpers ---------------------------------------------------------------------------------
def _intervals(mask) -> List[Tuple[int, int]]:
    """The contiguous runs of True in a 1-D mask as half-open index intervals [start, end)."""
    m = np.asarray(mask, dtype=bool).ravel()
    if m.size == 0:
        return []
    edges = np.diff(np.concatenate([[0], m.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def _shade(ax, mask, dt: float, color, samples: bool, gid: str, alpha: float = 0.2) -> int:
    """Shade each True interval of ``mask`` with ``axvspan``; returns how many spans were drawn.

    ``samples``: the mask is per state sample k at time k dt (each covers k dt +- dt/2, clipped to
    the run); otherwise it is per control step k, holding over [k dt, (k+1) dt).
    """
    m = np.asarray(mask, dtype=bool)
    shift = -0.5 if samples else 0.0
    end_time = (len(m) - 1 if samples else len(m)) * dt
    for start, end in _intervals(m):
        lo, hi = max((start + shift) * dt, 0.0), min((end + shift) * dt, end_time)
        ax.axvspan(lo, hi, color=color, alpha=alpha, lw=0, gid=gid)
    return len(_intervals(m))


def _as_list(result_or_results) -> list:
    if result_or_results is None:
        return []
    if isinstance(result_or_results, (list, tuple)):
        return list(result_or_results)
    return [result_or_results]


def _labels(results: Sequence, labels: Optional[Sequence[str]]) -> List[str]:
    """Given labels, or the part of (controller, confidence) that tells the results apart."""
    if labels is not None:
        labels = list(labels)
        if len(labels) != len(results):
            raise ValueError(f"labels: needs one per result ({len(results)}), got {len(labels)}")
        return [str(s) for s in labels]
    controllers = {r.controller for r in results}
    confidences = {float(r.confidence) for r in results}
    out = []
    for r in results:
        parts = []
        if len(controllers) > 1 or len(confidences) <= 1:
            parts.append(r.controller)
        if len(confidences) > 1:
            parts.append(f"1-α = {r.confidence:g}")
        out.append(", ".join(parts))
    return out


def _new_axes(ax, figsize=(6.0, 6.0)):
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=figsize, layout="constrained")
    return fig, fig.add_subplot()


def _positions(scenario, result) -> np.ndarray:
    return np.asarray(result.trajectory)[:, list(scenario.system.position_indices)]


def _draw_frame(ax, scenario):
    """Workspace box and targets (numbered, with their tolerance circles)."""
    ws = scenario.workspace
    if ws is not None:
        lo, hi = ws.lower, ws.upper
        ax.add_patch(patches.Rectangle(tuple(lo), *(hi - lo), fill=False, ec="k", lw=1.2,
                                       gid="workspace"))
        pad = 0.03 * float(np.max(hi - lo))
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
    for i, target in enumerate(np.asarray(scenario.targets)):
        ax.add_patch(patches.Circle(tuple(target), scenario.tolerance, fill=False, ec="tab:green",
                                    ls="--", lw=1.0, gid="target"))
        ax.plot(*target, marker="*", ms=11, color="tab:green", ls="none", gid="target_marker")
        ax.annotate(str(i + 1), target, xytext=(5, 5), textcoords="offset points",
                    color="darkgreen", fontweight="bold", gid="target_label")
    start = scenario.start_position
    ax.plot(*start, marker="o", ms=8, mfc="white", mec="k", ls="none", gid="start", label="start")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def _draw_robot(ax, scenario, p, color, alpha=1.0):
    """The robot at p: a disc of agent_radius, or a dot marker for a point robot (radius 0)."""
    if scenario.agent_radius > 0:
        return ax.add_patch(patches.Circle(tuple(p), scenario.agent_radius, fc=color, ec="k",
                                           lw=0.5, alpha=alpha, gid="robot"))
    return ax.plot(*p, marker="o", ms=6, mfc=color, mec="k", mew=0.5, ls="none", alpha=alpha,
                   gid="robot")[0]


def _move_robot(artist, p):
    if isinstance(artist, patches.Circle):
        artist.set_center(tuple(p))
    else:
        artist.set_data([p[0]], [p[1]])


# -- Fig. 2 ----------------------------------------------------------------------------------------
def _legend_outside(ax, handles, names) -> None:
    """The legend to the right of the axes, outside the workspace (constrained layout makes room)."""
    if handles:
        ax.legend(handles, names, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0,
                  fontsize="small", frameon=False)


def _zoom_centre(scenario, results) -> Optional[Tuple[np.ndarray, float]]:
    """Where and when the first run came closest to an obstacle (its position, the time), if it
    ever had one."""
    for r in results:
        d = np.asarray(r.clearance, dtype=float)
        if d.size and np.isfinite(d).any():
            k = int(np.nanargmin(np.where(np.isfinite(d), d, np.nan)))
            return _positions(scenario, r)[k], k * r.dt
    return None


def plot_trajectory(scenario, result_or_results=None, ax=None, show_waypoints: bool = False,
                    n_snapshots: int = 8, title: Optional[str] = None,
                    labels: Optional[Sequence[str]] = None, delta: Optional[float] = None,
                    zoom: Optional[bool] = None):
    """The robot's path among the targets and the moving obstacles (Fig. 2 of the paper).

    Moving obstacles are drawn at ``n_snapshots`` times evenly spread over the (longest) run,
    each snapshot filled with its time's colour (``TIME_CMAP``, a colour bar labelled "time of
    snapshot [s]"), and the robot at the same times ringed in the same colour; static obstacles
    are drawn once in grey. The obstacles grown by Delta (the tightened boundary) are a dashed
    red outline at the last snapshot; ``delta`` defaults to the largest finite margin of the
    results, 0 draws none. When Delta is small against the workspace (under
    ``ZOOM_FRACTION`` of its size) or ``zoom=True``, an inset magnifies the place where the
    first run came closest to an obstacle, with the obstacles where they were at that time (a
    box marks the place), so the grown outline can be
    told from the obstacle. Several results get one colour each, labelled by ``labels`` or by
    what tells them apart (controller, confidence). In a figure of its own the legend (runs,
    start, targets, obstacles, grown outline) and the zoom sit in a column beside the
    workspace; drawn into a given ``ax``, the legend goes below it and there is no zoom.
    """
    results = _as_list(result_or_results)
    labels = _labels(results, labels)
    side = None  # our own figure: a column beside the workspace for the legend and the zoom
    if ax is None:
        fig = Figure(figsize=(10.0, 6.5), layout="constrained")
        grid = fig.add_gridspec(2, 2, width_ratios=[3.0, 1.3])
        ax = fig.add_subplot(grid[:, 0])
        side = (fig.add_subplot(grid[0, 1]), grid[1, 1])
        side[0].set_axis_off()
    fig = ax.figure
    _draw_frame(ax, scenario)
    duration = max([r.steps * r.dt for r in results], default=0.0)
    if delta is None:
        deltas = [float(r.delta) for r in results if np.isfinite(r.delta)]
        delta = max(deltas, default=0.0)
    moving = any(ob.moving for ob in scenario.obstacles)
    n = max(int(n_snapshots), 1) if duration > 0 and moving else 1
    times = np.linspace(0.0, duration, n)
    cmap = colormaps[TIME_CMAP]
    norm = Normalize(0.0, duration if duration > 0 else 1.0)

    def draw_obstacles(target_ax, at_times) -> None:
        for ob in scenario.obstacles:
            for t in (at_times if ob.moving else [0.0]):
                colour = cmap(norm(t)) if ob.moving else STATIC_COLOR
                target_ax.add_patch(ob.patch(t, fc=colour, ec="k", lw=0.6, alpha=SNAPSHOT_ALPHA,
                                             gid="obstacle"))
            if delta > 0:
                t_ring = at_times[-1] if ob.moving else 0.0
                target_ax.add_patch(ob.margin_patch(t_ring, delta, fill=False, ec=MARGIN_COLOR,
                                                    ls="--", lw=1.0, gid="margin"))

    draw_obstacles(ax, times)
    for i, (r, label) in enumerate(zip(results, labels)):
        color = f"C{i}"
        p = _positions(scenario, r)
        ax.plot(p[:, 0], p[:, 1], color=color, lw=1.6, label=label or None, gid="trajectory")
        if n > 1:
            for t in times:
                k = min(int(round(t / r.dt)), len(p) - 1)
                robot = _draw_robot(ax, scenario, p[k], color)
                _ring(robot, cmap(norm(t)))
        else:
            _draw_robot(ax, scenario, p[-1], color)
        if show_waypoints and len(r.waypoints):
            ax.plot(r.waypoints[:, 0], r.waypoints[:, 1], ls="none", marker=".", ms=3,
                    color=color, alpha=0.5, label=f"waypoints ({label})" if label else "waypoints",
                    gid="waypoints")
    handles, names = ax.get_legend_handles_labels()
    if len(scenario.targets):
        handles.append(Line2D([], [], marker="*", ms=11, color="tab:green", ls="none"))
        names.append("targets (in order, tolerance dashed)")
    if scenario.obstacles:
        handles.append(patches.Patch(fc=STATIC_COLOR if not moving else cmap(0.5), ec="k", lw=0.6,
                                     alpha=SNAPSHOT_ALPHA))
        names.append("obstacles" + (" (colour: time)" if n > 1 else ""))
    if delta > 0 and scenario.obstacles:
        handles.append(patches.Patch(fill=False, ec=MARGIN_COLOR, ls="--", lw=1.0))
        names.append(f"grown by Δ = {delta:.3g} m" + (" (last snapshot)" if n > 1 else ""))
    if side is not None:
        side[0].legend(handles, names, loc="upper left", fontsize="small", frameon=False)
    elif handles:  # drawn into a given axes: the legend below it
        ax.legend(handles, names, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2,
                  fontsize="small", frameon=False)
    if n > 1:
        bar = fig.colorbar(ScalarMappable(norm, cmap), ax=ax, location="bottom", shrink=0.6,
                           pad=0.02, aspect=30)
        bar.set_label("time of snapshot [s]")
        bar.set_ticks(times)
        bar.set_ticklabels([f"{t:.1f}" for t in times])
    size = 0.0 if scenario.workspace is None else float(np.max(scenario.workspace.upper -
                                                               scenario.workspace.lower))
    closest = _zoom_centre(scenario, results) if scenario.obstacles else None
    if zoom is None:
        zoom = delta > 0 and size > 0 and delta < ZOOM_FRACTION * size
    if zoom and closest is not None and delta > 0 and side is not None:
        centre, t_close = closest
        inset = fig.add_subplot(side[1], gid="zoom")
        half = max(8.0 * delta, 3.0 * scenario.agent_radius, 0.04 * max(size, 1.0))
        draw_obstacles(inset, np.array([t_close]))  # the obstacles where they were then
        for i, r in enumerate(results):
            q = _positions(scenario, r)
            inset.plot(q[:, 0], q[:, 1], color=f"C{i}", lw=1.2)
        _draw_robot(inset, scenario, centre, "C0")
        inset.set_xlim(centre[0] - half, centre[0] + half)
        inset.set_ylim(centre[1] - half, centre[1] + half)
        inset.set_aspect("equal")
        inset.tick_params(labelsize="x-small")
        inset.set_title(f"closest approach, t = {t_close:.1f} s (zoom)", fontsize="small")
        ax.add_patch(patches.Rectangle((centre[0] - half, centre[1] - half), 2 * half, 2 * half,
                                       fill=False, ec="0.3", lw=0.8, gid="zoom_box"))
    if title is not None:
        ax.set_title(title)
    return fig


def _ring(artist, colour) -> None:
    """Outline a robot marker (disc patch or dot) in ``colour`` (its snapshot's time)."""
    if isinstance(artist, patches.Patch):
        artist.set_edgecolor(colour)
        artist.set_linewidth(1.8)
    else:
        artist.set_markeredgecolor(colour)
        artist.set_markeredgewidth(1.8)


# -- the other agents' regions at one step -----------------------------------------------------------
def plot_regions(scenario, result, step: int, obstacles: Sequence, predicted, radii, ax=None,
                 extent: Optional[float] = None, title: Optional[str] = None):
    """One control step among other agents: the obstacles as measured at ``step`` (grey), each
    one's predicted positions over the horizon (``predicted`` (M, N, 2), dots joined by a line)
    and its conformal region at every step k (a disc of radius ``radii`` (M, N) about the
    predicted position: where the agent's reference point lies with the calibrated confidence),
    the robot's path so far, its disc now and its MPC plan (``result.plans[step]``). The steps
    ahead are coloured by their time (``TIME_CMAP``, a colour bar "time ahead [s]") in the
    regions and the plan alike, so a planned position can be compared with the regions of the
    same time. Obstacles whose radii are all 0 (not moving) get no regions. ``extent``: the
    half-width of a view centred on the robot (None: the whole workspace). The legend sits
    beside the axes."""
    P = np.asarray(predicted, dtype=float)
    R = np.asarray(radii, dtype=float)
    if P.ndim != 3 or P.shape[2] != 2 or R.shape != P.shape[:2] or len(obstacles) != P.shape[0]:
        raise ValueError(f"predicted: must be (M, N, 2) with radii (M, N) for the M = {len(obstacles)} "
                         f"obstacles, got {P.shape} and {R.shape}")
    if not 0 <= int(step) < len(result.plans):
        raise ValueError(f"step: must be within the run's {len(result.plans)} control steps, got {step}")
    step = int(step)
    N, dt = P.shape[1], float(result.dt)
    fig, ax = _new_axes(ax, figsize=(9.0, 6.5))
    _draw_frame(ax, scenario)
    cmap = colormaps[TIME_CMAP]
    norm = Normalize(dt, N * dt)
    colours = [cmap(norm((k + 1) * dt)) for k in range(N)]
    for ob in obstacles:
        ax.add_patch(ob.patch(0.0, fc=STATIC_COLOR, ec="k", lw=0.6, alpha=SNAPSHOT_ALPHA, gid="obstacle"))
    for j in np.flatnonzero(R.max(axis=1) > 0):
        for k in range(N - 1, -1, -1):   # the largest (last) region underneath
            ax.add_patch(patches.Circle(tuple(P[j, k]), R[j, k], fill=False, ec=colours[k], lw=0.9,
                                        gid="region"))
        ax.plot(P[j, :, 0], P[j, :, 1], color="0.3", lw=0.6, gid="predicted_path")
        ax.scatter(P[j, :, 0], P[j, :, 1], c=colours, s=9, zorder=3, gid="predicted")
    p = _positions(scenario, result)
    ax.plot(p[:step + 1, 0], p[:step + 1, 1], color="C0", lw=1.4, label="robot's path", gid="trajectory")
    _draw_robot(ax, scenario, p[step], "C0", alpha=0.6)
    plan = np.asarray(result.plans[step], dtype=float)
    ax.plot(plan[:, 0], plan[:, 1], color="C3", lw=1.0, gid="plan")
    ax.scatter(plan[1:, 0], plan[1:, 1], c=colours[:len(plan) - 1], marker="s", s=14, ec="C3", lw=0.6,
               zorder=4, gid="plan_points")
    if extent is not None:
        ax.set_xlim(p[step, 0] - extent, p[step, 0] + extent)
        ax.set_ylim(p[step, 1] - extent, p[step, 1] + extent)
    handles, names = ax.get_legend_handles_labels()
    handles += [Line2D([], [], color="C3", marker="s", ms=4, lw=1.0),
                patches.Patch(fc=STATIC_COLOR, ec="k", lw=0.6, alpha=SNAPSHOT_ALPHA),
                Line2D([], [], color="0.3", marker="o", ms=3, mfc=cmap(0.5), mec=cmap(0.5), lw=0.6),
                patches.Patch(fill=False, ec=cmap(0.5), lw=0.9)]
    names += ["MPC plan (colour: time ahead)", "obstacles now", "predicted positions",
              "conformal regions (per step)"]
    _legend_outside(ax, handles, names)
    bar = fig.colorbar(ScalarMappable(norm, cmap), ax=ax, location="bottom", shrink=0.6, pad=0.02,
                       aspect=30)
    bar.set_label("time ahead [s]")
    ax.set_title(title if title is not None else f"t = {step * dt:.1f} s")
    return fig


# -- Fig. 3 ----------------------------------------------------------------------------------------
def outcome(result) -> str:
    """How a run ended, in one word: ``collided`` (a collision step), ``reached`` (every
    target), else its termination (``stalled``, ``max_steps``, ...)."""
    if result.collision_steps > 0:
        return "collided"
    return "reached" if result.reached_all else str(result.termination)


def _spread(values: Sequence[float], lo: float, hi: float, gap: float) -> np.ndarray:
    """Label heights (data units) near ``values`` but at least ``gap`` x (hi - lo) apart, in
    the values' order (each label keeps its line's rank), kept within [lo, hi] where they fit."""
    v = np.asarray(values, dtype=float)
    order = np.argsort(v, kind="stable")
    step = gap * (hi - lo)
    y = v[order].copy()
    for i in range(1, len(y)):
        y[i] = max(y[i], y[i - 1] + step)
    overflow = y[-1] - hi if len(y) else 0.0
    if overflow > 0:  # shift down as far as the bottom allows
        y -= min(overflow, max(y[0] - lo, 0.0))
    out = np.empty_like(y)
    out[order] = y
    return out


def plot_clearance(results, labels: Optional[Sequence[str]] = None, ax=None,
                   shade: str = "collisions", title: Optional[str] = None):
    """Clearance of the robot's disc over time, t = k dt (Fig. 3 of the paper): the true signed
    distance from the robot's disc (radius ``agent_radius``) to the nearest obstacle, negative
    when they overlap.

    One solid line per result (typically confidence levels 0.98, 0.5, 0.1 and 0), labelled with
    how it ended (``outcome``: reached, stalled, collided, ...); its margin Delta in the same
    colour with its own dash pattern and its value at the right edge (labels spread so they do
    not overlap); a zero line; and the intervals shaded in the run's colour:
    ``shade="collisions"`` where the robot overlapped an obstacle or left the workspace
    (clearance < 0 or workspace_clearance < 0), ``"slack"`` where a slack of the MPC was active
    (Fig. 4, right), ``"none"`` for no shading. A run that stalled (did not finish and ran more
    than ``STALL_FACTOR`` times as long as the longest finished one) is cut at 1.15 times that
    length, with a note of how long it ran, so it does not squash the others.
    """
    if shade not in ("collisions", "slack", "none"):
        raise ValueError(f"shade: must be 'collisions', 'slack' or 'none', got {shade!r}")
    results = _as_list(results)
    labels = _labels(results, labels)
    fig, ax = _new_axes(ax, figsize=(8.0, 3.8))
    ax.axhline(0.0, color="k", lw=0.8, gid="zero")
    ends = [r.dt * (len(r.clearance) - 1) for r in results]
    finished = [e for e, r in zip(ends, results) if r.reached_all]
    t_max = max(finished) * 1.15 if finished and max(ends) > STALL_FACTOR * max(finished) else None
    margins = []
    for i, (r, label, end) in enumerate(zip(results, labels, ends)):
        color = f"C{i}"
        d = np.asarray(r.clearance, dtype=float)
        t = r.dt * np.arange(len(d))
        name = f"{label} ({outcome(r)})" if label else outcome(r)
        ax.plot(t, np.where(np.isfinite(d), d, np.nan), color=color, lw=1.4, label=name,
                gid="clearance")
        if np.isfinite(r.delta):
            ax.axhline(r.delta, color=color, ls=DELTA_DASHES[i % len(DELTA_DASHES)], lw=1.1,
                       gid="delta")
            margins.append((float(r.delta), color))
        if t_max is not None and end > t_max:
            ax.annotate(f"runs on to {end:.0f} s →", xy=(1.0, 0.02 + 0.06 * i),
                        xycoords="axes fraction", ha="right", color=color, fontsize="x-small",
                        gid="cut")
        if shade == "collisions":
            mask = (d < 0) | (np.asarray(r.workspace_clearance) < 0)
            _shade(ax, mask, r.dt, color, samples=True, gid="collision")
        elif shade == "slack":
            _shade(ax, r.slack_active, r.dt, color, samples=False, gid="slack")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("clearance of the robot's disc [m]")
    ax.set_xlim(left=0.0, right=t_max)
    if margins:
        lo, hi = ax.get_ylim()
        heights = _spread([m for m, _ in margins], lo, hi, LABEL_GAP)
        for (m, color), y in zip(margins, heights):
            ax.annotate(f"Δ {m:.3g}", xy=(1.0, m), xycoords=("axes fraction", "data"),
                        xytext=(1.0, y), textcoords=("axes fraction", "data"), color=color,
                        fontsize="x-small", va="center", annotation_clip=False, gid="delta_label",
                        arrowprops=None if abs(y - m) < 1e-12 * max(1.0, abs(m)) else
                        dict(arrowstyle="-", color=color, lw=0.6))
        ax.set_ylim(lo, hi)
    handles, names = ax.get_legend_handles_labels()
    if margins:  # a key for the dashed lines, not drawn
        handles.append(Line2D([], [], color="0.4", ls="--", lw=1.0))
        names.append("Δ (same colour)")
    shaded = {"collisions": "shaded: collision", "slack": "shaded: slack active"}.get(shade)
    if shaded and any(a.get_gid() in ("collision", "slack") for a in ax.patches):
        handles.append(patches.Patch(color="0.4", alpha=0.2, lw=0))
        names.append(shaded)
    _legend_outside(ax, handles, names)
    if title is not None:
        ax.set_title(title)
    return fig


# -- Fig. 4 ----------------------------------------------------------------------------------------
def plot_rg_vs_soft(scenario, rg_result, soft_result,
                    labels: Sequence[str] = ("reference generator", "soft constraints only")):
    """Reference generator against the soft-constraints-only baseline (Fig. 4 of the paper):
    both trajectories (left), both clearances over time with the slack-active intervals shaded
    in each run's colour (right; its title says whether any slack was active)."""
    fig = Figure(figsize=(14.0, 5.5), layout="constrained")
    left, right = fig.subplots(1, 2, width_ratios=[1.0, 1.2])
    pair = [rg_result, soft_result]
    plot_trajectory(scenario, pair, ax=left, labels=labels)
    plot_clearance(pair, labels=labels, ax=right, shade="slack")
    left.set_title("trajectories")
    spans = sum(a.get_gid() == "slack" for a in right.patches)
    right.set_title("clearance" + (" (shaded: slack active)" if spans else " (no slack was active)"))
    return fig


# -- animation -------------------------------------------------------------------------------------
def animate_run(scenario, result, path, fps: Optional[float] = None, stride: int = 2,
                dpi: int = 100, size: float = 8.0) -> Path:
    """Write an animated GIF of one run: the robot, the obstacles moving, the targets, the MPC's
    planned positions (``result.plans[k]``) and the reference waypoints, every ``stride`` steps,
    at real time by default (``fps`` = 1 / (stride dt)), ``size`` x ``dpi`` pixels square (800
    by default), the time in the title. Written atomically (``kcpmpc.core.atomic``). Returns
    the path written. Needs pillow (a dependency of matplotlib)."""
    try:
        import PIL  # noqa: F401
    except ImportError as exc:  # pragma: no cover - pillow ships with matplotlib
        raise RuntimeError("animate_run needs pillow to write a GIF") from exc
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    path = Path(path)
    stride = max(int(stride), 1)
    rate = 1.0 / (stride * result.dt) if fps is None else float(fps)
    fig = Figure(figsize=(size, size), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    _draw_frame(ax, scenario)
    p = _positions(scenario, result)
    ax.plot(p[:, 0], p[:, 1], color="C0", lw=0.8, alpha=0.25)
    obstacles = [(ob, ax.add_patch(ob.patch(0.0, fc=OBSTACLE_COLOR, ec="k", alpha=0.6)))
                 for ob in scenario.obstacles]
    trail, = ax.plot([], [], color="C0", lw=1.6, label="robot's path")
    plan, = ax.plot([], [], color="C1", marker=".", ms=3, lw=0.8, label="MPC plan")
    refs, = ax.plot([], [], color="C3", lw=0.8, alpha=0.5, label="reference waypoints")
    waypoint, = ax.plot([], [], color="C3", marker="x", ms=8, ls="none", label="current waypoint")
    robot = _draw_robot(ax, scenario, p[0], "C0")
    handles, names = ax.get_legend_handles_labels()
    _legend_outside(ax, handles, names)
    frames = list(range(0, len(p), stride))
    if frames[-1] != len(p) - 1:
        frames.append(len(p) - 1)

    def update(k):
        t = k * result.dt
        for ob, patch in obstacles:
            ob.move_patch(patch, t)
        _move_robot(robot, p[k])
        trail.set_data(p[:k + 1, 0], p[:k + 1, 1])
        if k < len(result.plans):
            plan.set_data(result.plans[k][:, 0], result.plans[k][:, 1])
            refs.set_data(result.waypoints[:k + 1, 0], result.waypoints[:k + 1, 1])
            waypoint.set_data([result.waypoints[k, 0]], [result.waypoints[k, 1]])
        else:
            plan.set_data([], [])
            waypoint.set_data([], [])
        ax.set_title(f"t = {t:.1f} s")
        return [trail, plan, refs, waypoint, robot] + [patch for _, patch in obstacles]

    anim = FuncAnimation(fig, update, frames=frames, blit=False)
    with atomic_path(path) as tmp:
        writer = PillowWriter(fps=rate)  # type: ignore[arg-type]  # a float rate works: 1000/fps ms
        anim.save(str(tmp), writer=writer, dpi=dpi)
    return path


# -- timing ----------------------------------------------------------------------------------------
def plot_timing(qp_ms, nlp_ms=None, ax=None, labels: Sequence[str] = ("QP (half-spaces)", "NLP")):
    """Histograms of per-step solve times on a log time axis, medians dashed (timing benchmark:
    the QP with half-space constraints against the NLP with the exact distance)."""
    fig, ax = _new_axes(ax, figsize=(6.0, 3.5))
    series = [np.asarray(s, dtype=float) for s in (qp_ms, nlp_ms) if s is not None]
    series = [s[np.isfinite(s) & (s > 0)] for s in series]
    values = np.concatenate(series) if series else np.zeros(0)
    if values.size:
        lo, hi = values.min(), values.max()
        bins = np.geomspace(lo, hi * 1.0001 if hi > lo else lo * 1.1, 40)
        for i, (s, label) in enumerate(zip(series, labels)):
            if s.size:
                ax.hist(s, bins=bins, color=f"C{i}", alpha=0.6,
                        label=f"{label} (median {np.median(s):.2g} ms)")
                ax.axvline(np.median(s), color=f"C{i}", ls="--", lw=1.0)
        ax.legend(loc="best", fontsize="small")
    ax.set_xscale("log")
    ax.set_xlabel("solve time per step [ms]")
    ax.set_ylabel("steps")
    return fig
