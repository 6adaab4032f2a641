"""Figures (kcpmpc.app.plotting): artists drawn, PNG/GIF written, interval helper edge cases."""
import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest
from matplotlib import patches
from matplotlib.figure import Figure

from kcpmpc.models.data import collect_random
from kcpmpc.models.lifting import make_model
from kcpmpc.app.plotting import (MARGIN_COLOR, TIME_CMAP, _intervals, _spread, animate_run,
                                 outcome, plot_clearance, plot_regions, plot_rg_vs_soft,
                                 plot_timing, plot_trajectory)
from kcpmpc.world.obstacles import Circle
from kcpmpc.world.scenario import parse_scenario
from kcpmpc.loop.closedloop import RunResult
from kcpmpc.control.controllers import run_scenario

SCENARIO = {
    "name": "plot-test",
    "system": {"name": "unicycle", "dt": 0.1},
    "start": [-1.5, -1.5, 0.0],
    "targets": [[0.0, 1.0], [1.5, -1.0]],
    "tolerance": 0.1,
    "workspace": {"lower": [-2.0, -2.0], "upper": [2.0, 2.0]},
    "obstacles": [
        {"shape": "circle", "center": [-0.5, 0.0], "radius": 0.3, "velocity": [0.1, 0.0],
         "reverse_every": 2.0},
        {"shape": "polygon", "vertices": [[0.8, -0.3], [1.2, -0.3], [1.2, 0.1]],
         "velocity": [0.0, 0.1]},
        {"shape": "circle", "center": [0.5, 1.5], "radius": 0.2},
    ],
}


@pytest.fixture
def scenario():
    return parse_scenario(SCENARIO)


def fake_result(clearance, slack=None, controller="rg", confidence=0.9, delta=0.05, dt=0.1,
                workspace_clearance=None):
    """A RunResult with a straight path and the given clearance (steps + 1,)."""
    clearance = np.asarray(clearance, dtype=float)
    steps = len(clearance) - 1
    s = np.linspace(0.0, 1.0, steps + 1)
    traj = np.stack([-1.5 + 2.0 * s, -1.5 + 2.5 * s, np.zeros_like(s)], axis=1)
    slack = np.zeros(steps, dtype=bool) if slack is None else np.asarray(slack, dtype=bool)
    wall = (np.full(steps + 1, 0.5) if workspace_clearance is None
            else np.asarray(workspace_clearance, dtype=float))
    plans = np.repeat(traj[1:, None, :2], 4, axis=1) + 0.02 * np.arange(4)[None, :, None]
    collisions = (clearance[1:] < 0) | (wall[1:] < 0)
    return RunResult(
        scenario="plot-test", controller=controller, confidence=confidence, delta=delta, dt=dt,
        reached_all=False, targets_reached=0, steps=steps, collision_steps=int(collisions.sum()),
        min_clearance=float(clearance.min()), slack_active_steps=int(slack.sum()),
        solver_failures=0, step_ms=list(np.linspace(1.0, 3.0, steps)), trajectory=traj,
        inputs=np.zeros((steps, 2)), predictions=traj[1:], clearance=clearance,
        workspace_clearance=wall, slack_active=slack, waypoints=traj[1:, :2] + 0.1,
        plans=plans, targets=np.array(SCENARIO["targets"], dtype=float))


def gids(ax, kind, gid):
    return [a for a in getattr(ax, kind) if a.get_gid() == gid]


def saves(fig, tmp_path, name="fig.png"):
    path = tmp_path / name
    fig.savefig(path, dpi=40)
    return path.stat().st_size > 0


# -- _intervals ----------------------------------------------------------------------------
@pytest.mark.parametrize("mask, expected", [
    ([], []),
    ([False, False, False], []),
    ([True, True, True], [(0, 3)]),
    ([True, False, False], [(0, 1)]),
    ([False, False, True], [(2, 3)]),
    ([True, False, True, True, False, True], [(0, 1), (2, 4), (5, 6)]),
    ([False, True, True, False], [(1, 3)]),
])
def test_intervals(mask, expected):
    assert _intervals(np.array(mask, dtype=bool)) == expected


def test_intervals_accepts_lists_and_ints():
    assert _intervals([0, 1, 1, 0, 1]) == [(1, 3), (4, 5)]


# -- Fig. 2 --------------------------------------------------------------------------------
def test_trajectory_one_result(scenario, tmp_path):
    res = fake_result(np.full(21, 0.4))
    fig = plot_trajectory(scenario, res, n_snapshots=5, show_waypoints=True, title="run")
    assert isinstance(fig, Figure)
    ax = fig.axes[0]
    assert len(gids(ax, "lines", "trajectory")) == 1
    assert len(gids(ax, "lines", "waypoints")) == 1
    assert len(gids(ax, "lines", "start")) == 1
    # two moving obstacles at 5 times, one static obstacle once
    obstacles = gids(ax, "patches", "obstacle")
    assert len(obstacles) == 2 * 5 + 1
    assert sum(isinstance(p, patches.Polygon) for p in obstacles) == 5
    circle0 = [p for p in obstacles if isinstance(p, patches.Circle) and p.get_radius() == 0.3]
    # each snapshot is filled with its time's colour: t = 0, 0.5, ..., 2 s on the colour bar
    cmap = matplotlib.colormaps[TIME_CMAP]
    for p, t in zip(circle0, np.linspace(0.0, 2.0, 5)):
        assert matplotlib.colors.same_color(p.get_facecolor()[:3], cmap(t / 2.0)[:3])
    # the circle is drawn where it is at each time (triangle wave, reverses at t = 2 s)
    assert circle0[-1].center == pytest.approx(tuple(scenario.obstacles[0].center_at(2.0)))
    # the polygon is translated by displacement(t)
    poly = [p for p in obstacles if isinstance(p, patches.Polygon)][-1]
    expected = scenario.obstacles[1].vertices + scenario.obstacles[1].displacement(2.0)
    assert np.allclose(poly.get_xy()[:3], expected)
    # targets with tolerance circles and the workspace box; one tightened ring per obstacle
    assert len(gids(ax, "patches", "target")) == 2
    assert len(gids(ax, "patches", "workspace")) == 1
    assert len(gids(ax, "patches", "margin")) == 3
    assert [t.get_text() for t in ax.texts if t.get_gid() == "target_label"] == ["1", "2"]
    assert ax.get_aspect() == 1.0
    assert ax.get_title() == "run"
    assert saves(fig, tmp_path)


def test_trajectory_legend_colour_bar_and_grown_outline(scenario):
    fig = plot_trajectory(scenario, fake_result(np.full(21, 0.4)), n_snapshots=5)
    ax = fig.axes[0]
    legend = [a.get_legend() for a in fig.axes if a.get_legend()][0]
    texts = [t.get_text() for t in legend.get_texts()]
    assert texts == ["start", "rg", "targets (in order, tolerance dashed)",
                     "obstacles (colour: time)", "grown by Δ = 0.05 m (last snapshot)"]
    # the legend sits outside the workspace, in the column beside it
    assert legend.axes is not ax and not legend.axes.axison
    # a colour bar for the snapshots' times, its ticks at the snapshot times
    bar = [a for a in fig.axes if a.get_xlabel() == "time of snapshot [s]"]
    assert len(bar) == 1
    assert [t.get_text() for t in bar[0].get_xticklabels()] == ["0.0", "0.5", "1.0", "1.5", "2.0"]
    # the grown outline is dashed and in its own colour, not the obstacles' black edge
    ring = gids(ax, "patches", "margin")[0]
    assert ring.get_linestyle() == "--" and not ring.get_fill()
    assert matplotlib.colors.same_color(ring.get_edgecolor()[:3], MARGIN_COLOR)
    # the robot at each snapshot is ringed in that snapshot's colour
    robots = gids(ax, "lines", "robot")
    cmap = matplotlib.colormaps[TIME_CMAP]
    assert len(robots) == 5
    assert matplotlib.colors.same_color(robots[-1].get_markeredgecolor()[:3], cmap(1.0)[:3])


def test_trajectory_zoom_inset_where_delta_is_small(scenario):
    res = fake_result(np.linspace(0.5, 0.01, 21), delta=0.03)  # closest at the end of the run
    ax = plot_trajectory(scenario, res).axes[0]
    inset = [a for a in ax.figure.axes if a.get_gid() == "zoom"]
    assert len(inset) == 1  # 0.03 m against a 4 m workspace
    end = res.trajectory[-1, :2]
    lo, hi = inset[0].get_xlim()
    assert lo < end[0] < hi and len(gids(inset[0], "patches", "margin")) == 3
    # the obstacles drawn once each, where they were at the closest approach (t = 2 s)
    drawn = gids(inset[0], "patches", "obstacle")
    assert len(drawn) == 3 and inset[0].get_title() == "closest approach, t = 2.0 s (zoom)"
    circle = [p for p in drawn if isinstance(p, patches.Circle) and p.get_radius() == 0.3][0]
    assert circle.center == pytest.approx(tuple(scenario.obstacles[0].center_at(2.0)))
    big = plot_trajectory(scenario, fake_result(np.full(21, 0.4), delta=0.3)).axes[0]
    assert not [a for a in big.figure.axes if a.get_gid() == "zoom"]


def test_trajectory_several_results_colours_and_no_margin(scenario):
    results = [fake_result(np.full(11, 0.4), confidence=c) for c in (0.98, 0.5, 0.0)]
    fig = plot_trajectory(scenario, results, delta=0.0)
    ax = fig.axes[0]
    lines = gids(ax, "lines", "trajectory")
    assert len(lines) == 3
    assert len({ln.get_color() for ln in lines}) == 3
    assert [ln.get_label() for ln in lines] == ["1-α = 0.98", "1-α = 0.5", "1-α = 0"]
    assert not gids(ax, "patches", "margin")


def test_trajectory_robot_disc_and_scenario_only(scenario):
    scenario.agent_radius = 0.1
    fig = plot_trajectory(scenario, fake_result(np.full(11, 0.4)), n_snapshots=4)
    robots = gids(fig.axes[0], "patches", "robot")
    assert len(robots) == 4 and all(r.get_radius() == 0.1 for r in robots)
    fig = plot_trajectory(scenario)  # no run: the obstacles at t = 0 only
    assert len(gids(fig.axes[0], "patches", "obstacle")) == 3


def test_trajectory_draws_into_given_axes(scenario):
    fig = Figure()
    ax = fig.add_subplot()
    assert plot_trajectory(scenario, fake_result(np.full(5, 0.4)), ax=ax) is fig


def test_labels_must_match_results(scenario):
    with pytest.raises(ValueError, match="labels"):
        plot_trajectory(scenario, [fake_result(np.full(5, 0.4))], labels=["a", "b"])


# -- Fig. 3 --------------------------------------------------------------------------------
def test_clearance_shades_each_collision_interval(tmp_path):
    d = np.full(31, 0.3)
    d[5:8] = -0.05      # first collision interval
    d[20:22] = -0.01    # second one
    wall = np.full(31, 0.5)
    wall[28] = -0.1     # third: left the workspace
    collide = fake_result(d, confidence=0.0, delta=0.0, workspace_clearance=wall)
    safe = fake_result(np.full(31, 0.2), confidence=0.98, delta=0.08)
    fig = plot_clearance([safe, collide], labels=["98 %", "0 %"])
    ax = fig.axes[0]
    lines = gids(ax, "lines", "clearance")
    assert len(lines) == 2
    assert np.allclose(lines[1].get_xdata(), 0.1 * np.arange(31))
    assert len(gids(ax, "lines", "zero")) == 1
    deltas = gids(ax, "lines", "delta")
    assert [ln.get_ydata()[0] for ln in deltas] == [0.08, 0.0]
    assert [ln.get_color() for ln in deltas] == [ln.get_color() for ln in lines]
    spans = gids(ax, "patches", "collision")
    assert len(spans) == 3
    lo, hi = spans[0].get_x(), spans[0].get_x() + spans[0].get_width()
    assert (lo, hi) == pytest.approx((0.45, 0.75))  # samples 5..7 at t = 0.5..0.7, +- dt/2
    assert all(matplotlib.colors.same_color(s.get_facecolor()[:3], lines[1].get_color())
               for s in spans)
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert texts == ["98 % (max_steps)", "0 % (collided)", "Δ (same colour)", "shaded: collision"]
    assert ax.get_ylabel() == "clearance of the robot's disc [m]"
    assert saves(fig, tmp_path)


def test_clearance_margins_have_distinct_dashes_and_values():
    results = [fake_result(np.full(11, 0.3), confidence=c, delta=d)
               for c, d in ((0.98, 0.03), (0.5, 0.013), (0.1, 0.006), (0.0, 0.0))]
    ax = plot_clearance(results).axes[0]
    deltas = gids(ax, "lines", "delta")
    assert all(ln.is_dashed() for ln in deltas)
    texts = [t for t in ax.texts if t.get_gid() == "delta_label"]
    assert [t.get_text() for t in texts] == ["Δ 0.03", "Δ 0.013", "Δ 0.006", "Δ 0"]
    assert [t.get_color() for t in texts] == [ln.get_color() for ln in deltas]
    # close margins: the labels are spread apart (in the margins' order), not on top of each other
    lo, hi = ax.get_ylim()
    heights = np.array([t.xyann[1] for t in texts])
    assert np.all(np.diff(np.sort(heights)) >= 0.05 * (hi - lo) - 1e-12)
    assert list(np.argsort(heights)) == list(np.argsort([0.03, 0.013, 0.006, 0.0]))


def test_spread_keeps_order_and_gap_and_leaves_far_values_alone():
    assert np.allclose(_spread([0.0, 1.0, 0.5], 0.0, 1.0, 0.1), [0.0, 1.0, 0.5])
    y = _spread([0.3, 0.31, 0.305], 0.0, 1.0, 0.1)
    assert np.allclose(np.sort(y), [0.3, 0.4, 0.5]) and list(np.argsort(y)) == [0, 2, 1]
    y = _spread([0.98, 0.99, 1.0], 0.0, 1.0, 0.1)  # at the top: pushed down to fit
    assert y.max() <= 1.0 + 1e-12 and np.allclose(np.diff(np.sort(y)), 0.1)


def test_outcome_words():
    r = fake_result(np.full(5, 0.3))
    assert outcome(r) == "max_steps"
    r.reached_all = True
    assert outcome(r) == "reached"
    r.collision_steps = 1
    assert outcome(r) == "collided"


def test_clearance_time_axis_not_squashed_by_a_stalled_run():
    done = [fake_result(np.full(n, 0.3)) for n in (81, 91)]    # 8 s and 9 s
    for r in done:
        r.reached_all = True
    stalled = fake_result(np.full(301, 0.3))                  # gave up after 30 s
    ax = plot_clearance(done + [stalled]).axes[0]
    assert ax.get_xlim()[1] == pytest.approx(1.15 * 9.0)
    assert [t.get_text() for t in ax.texts if t.get_gid() == "cut"] == ["runs on to 30 s →"]
    ax = plot_clearance(done).axes[0]                          # nothing to cut
    assert not [t for t in ax.texts if t.get_gid() == "cut"] and ax.get_xlim()[1] >= 9.0


def test_clearance_infinite_delta_and_no_obstacles():
    res = fake_result(np.full(6, np.inf), delta=np.inf)
    ax = plot_clearance(res).axes[0]
    assert not gids(ax, "lines", "delta")
    assert np.all(np.isnan(gids(ax, "lines", "clearance")[0].get_ydata()))


def test_clearance_rejects_unknown_shading():
    with pytest.raises(ValueError, match="shade"):
        plot_clearance([fake_result(np.full(4, 0.2))], shade="everything")


# -- Fig. 4 --------------------------------------------------------------------------------
def test_rg_vs_soft(scenario, tmp_path):
    rg = fake_result(np.full(21, 0.3), controller="rg")
    slack = np.zeros(20, dtype=bool)
    slack[[0, 1, 7, 19]] = True  # three slack-active intervals, one at each end
    soft = fake_result(np.linspace(0.5, -0.1, 21), controller="soft", slack=slack)
    fig = plot_rg_vs_soft(scenario, rg, soft)
    left, right = fig.axes[:2]  # then the colour bar of the snapshots
    assert len(gids(left, "lines", "trajectory")) == 2
    assert len(gids(right, "lines", "clearance")) == 2
    spans = gids(right, "patches", "slack")
    assert len(spans) == 3
    assert spans[-1].get_x() + spans[-1].get_width() == pytest.approx(2.0)  # step 19 until t=2
    assert not gids(right, "patches", "collision")
    assert right.get_title() == "clearance (shaded: slack active)"
    assert saves(fig, tmp_path)
    # no slack anywhere: the title does not promise shading
    fig = plot_rg_vs_soft(scenario, rg, fake_result(np.full(21, 0.3), controller="soft"))
    assert fig.axes[1].get_title() == "clearance (no slack was active)"
    assert not gids(fig.axes[1], "patches", "slack")


# -- animation and timing ------------------------------------------------------------------
def test_animate_run_writes_gif(scenario, tmp_path):
    from PIL import Image
    res = fake_result(np.full(9, 0.3))
    out = animate_run(scenario, res, tmp_path / "run.gif", stride=4, dpi=40, size=20.0)
    assert out == tmp_path / "run.gif" and out.stat().st_size > 0
    with Image.open(out) as im:
        assert im.format == "GIF"
        assert im.n_frames == 3  # steps 0, 4, 8
        assert im.size == (800, 800)
        assert im.info["duration"] == pytest.approx(400, abs=10)  # real time: 4 steps of 0.1 s
    assert [p.name for p in tmp_path.iterdir()] == ["run.gif"]  # no temporary left behind


def test_plot_timing(tmp_path):
    fig = plot_timing([1.0, 1.5, 2.0, 3.0], [20.0, 35.0, 50.0])
    ax = fig.axes[0]
    assert ax.get_xscale() == "log"
    assert len(ax.get_legend().get_texts()) == 2
    assert saves(fig, tmp_path)
    assert isinstance(plot_timing([]), Figure)


# -- with a real closed-loop run -----------------------------------------------------------
def test_real_run_result_plots(scenario, tmp_path):
    """The figures accept what run_scenario returns (a quickly fitted model, a few steps)."""
    data = collect_random(scenario.system, 20, 30, seed=0)
    model = make_model("bilinear", scenario.system, 11).fit_trajectories(data)
    res = run_scenario(scenario, model, "rg", delta=0.02, confidence=0.9, max_steps=12)
    assert res.plans.shape[0] == res.steps
    assert saves(plot_trajectory(scenario, res, show_waypoints=True), tmp_path, "a.png")
    assert saves(plot_clearance([res]), tmp_path, "b.png")
    assert saves(plot_rg_vs_soft(scenario, res, res), tmp_path, "c.png")
    assert animate_run(scenario, res, tmp_path / "r.gif", stride=6).stat().st_size > 0


# -- the other agents' regions at one step -------------------------------------------------------
def test_regions_draw_each_moving_agents_discs_in_the_plans_time_colours(scenario, tmp_path):
    res = fake_result(np.full(21, 0.4))          # plans of N = 3 steps ahead
    step, N = 7, 3
    obstacles = [Circle([0.5, 0.5], 0.2), Circle([-1.0, 1.0], 0.25), Circle([1.5, 1.5], 0.3)]
    P = np.array([[[0.5 + 0.1 * k, 0.5] for k in range(1, N + 1)],
                  [[-1.0, 1.0 - 0.1 * k] for k in range(1, N + 1)],
                  [[1.5, 1.5]] * N])
    R = np.array([[0.05, 0.1, 0.2], [0.04, 0.08, 0.12], [0.0, 0.0, 0.0]])   # the third static
    fig = plot_regions(scenario, res, step, obstacles, P, R, title="crowd")
    ax = fig.axes[0]
    regions = gids(ax, "patches", "region")
    assert len(regions) == 2 * N                 # none for the static obstacle
    drawn = sorted((tuple(np.round(c.center, 9)), round(c.radius, 9)) for c in regions)
    expected = sorted((tuple(np.round(P[j, k], 9)), round(R[j, k], 9)) for j in (0, 1) for k in range(N))
    assert drawn == expected
    assert len(gids(ax, "patches", "obstacle")) == 3
    # the plan is the run's plan at that step, its points coloured as the regions of the same step
    plan = gids(ax, "lines", "plan")[0]
    np.testing.assert_allclose(np.c_[plan.get_xdata(), plan.get_ydata()], res.plans[step])
    plan_colours = gids(ax, "collections", "plan_points")[0].get_facecolors()
    for k in range(N):
        at_k = [c for c in regions if np.allclose(c.center, P[0, k])][0]
        np.testing.assert_allclose(at_k.get_edgecolor(), plan_colours[k])
    assert not np.allclose(plan_colours[0], plan_colours[-1])
    path = gids(ax, "lines", "trajectory")[0]
    assert len(path.get_xdata()) == step + 1
    legend = ax.get_legend()
    assert legend is not None and legend.get_bbox_to_anchor().x0 > ax.get_window_extent().x1 - 1
    assert "time ahead [s]" in [a.get_xlabel() for a in fig.axes[1:]]
    assert ax.get_title() == "crowd"
    assert saves(fig, tmp_path)
    with pytest.raises(ValueError, match="predicted"):
        plot_regions(scenario, res, step, obstacles[:2], P, R)
    with pytest.raises(ValueError, match="step"):
        plot_regions(scenario, res, 99, obstacles, P, R)
