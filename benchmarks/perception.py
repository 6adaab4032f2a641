"""From scan to action: perception time per scan, and runs from the lidar beside runs from the truth.

Part 1, perception time: on random worlds (``kcpmpc.world.scenario.random_scenario``, the
unicycle's, with a wall across each), a simulated 360-beam lidar (``kcpmpc.world.Lidar()``'s
defaults: 8 m, 1 cm noise) scans from ``SCANS`` poses along the straight line from the start to
the target, and ``kcpmpc.perception.Perception`` turns each scan into tracked convex obstacles:
the wall time of each ``update`` (segmentation, outlines, tracking), its median and p95 over all
scans, on one process, and the CPU time of the calling thread (``time.thread_time``: what the
update costs when the process is not waiting for a core; the machine's load average is recorded
beside both). Each object's outline is compared with shapely's geometry of its cluster
(``outline_tightness``): its area over that of the convex hull of the cluster's returns and backs
grown by the inflation, and whether it contains that grown hull.

Part 2, closed loop: on random tasks of the benchmark set (``kcpmpc.app.experiments``), the
deployment controller (reference generator + QP, the default bilinear model, the margin at
confidence 0.98) given the true obstacles (``run_scenario``) and given only what the lidar
perceives (``kcpmpc.control.run_perceived``; collisions judged on the truth), and the CBF-QP
peer (``--controller cbf``) given the true obstacles: reached, collision steps, minimum clearance,
time to goal, control step and perception ms.

Full: 20 perception worlds, 20 tasks. ``--quick``: 3 worlds, 2 tasks of at most 150 steps.
The figure: one scan of the first world, its clusters, the convex obstacles perceived and the
MPC's half-spaces at the robot (``scan_figure``).
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

from kcpmpc.app import experiments as C

SCANS = 40
CONFIDENCE = 0.98


def perception_world(seed: int, index: int):
    """A random task with a 4 m wall beside its path, 1.5 m off (a straight run the scan makes
    a wall of)."""
    from kcpmpc.world import Wall, random_scenario

    rng = np.random.default_rng([seed, 104729, index])
    s = random_scenario(rng, system="unicycle")
    mid = 0.5 * (s.start_position + s.targets[-1])
    along = s.targets[-1] - s.start_position
    along = along / max(np.linalg.norm(along), 1e-9)
    side = mid + 1.5 * np.array([-along[1], along[0]])
    s.obstacles.append(Wall([side - 2.0 * along, side + 2.0 * along], 0.1))
    return s


def time_perception(seed: int, index: int) -> dict:
    from kcpmpc.perception import Perception
    from kcpmpc.world import Lidar, snapshot

    s = perception_world(seed, index)
    lidar, perception = Lidar(), Perception()
    rng = np.random.default_rng([seed, index])
    ms, cpu_ms, tracks, tight = [], [], [], []
    for k, a in enumerate(np.linspace(0.0, 1.0, SCANS)):
        p = (1 - a) * s.start_position + a * s.targets[-1]
        heading = float(np.arctan2(*(s.targets[-1] - s.start_position)[::-1]))
        t = k * s.dt
        scan = lidar.scan([snapshot(o, t) for o in s.obstacles], [*p, heading], t, rng)
        cpu = time.thread_time()
        perception.update(scan)
        cpu_ms.append(1e3 * (time.thread_time() - cpu))
        ms.append(perception.elapsed_ms)
        tracks.append(perception.track_count)
        tight += outline_tightness(perception.last, scan, perception.shapes)
    return {"world": index, "obstacles": len(s.obstacles), "perception_ms": ms, "cpu_ms": cpu_ms,
            "tracks": tracks, "tightness": tight}


def outline_tightness(seen, scan, shapes) -> list:
    """Each perceived object's outline against shapely's geometry of its cluster: (its area over
    that of the convex hull of the cluster's returns and backs grown by the inflation, whether it
    contains that grown hull to 1e-6 m)."""
    import shapely

    seg, grow, out = seen.segments, shapes.inflation(scan), []
    for ob, label in zip(seen.objects, seen.object_labels):
        mine = seg.labels == label
        p = seg.points[mine]
        back = p + (p - scan.pose[:2]) * (shapes.depth / seg.ranges[mine])[:, None]
        grown = shapely.MultiPoint(np.vstack([p, back])).convex_hull.buffer(grow, 64)
        outline = shapely.Polygon(ob.vertices)
        out.append([outline.area / grown.area, bool(outline.buffer(1e-6).contains(grown))])
    return out


def timed_perception():
    """A ``Perception`` that keeps each update's thread CPU time and wall time [ms] in
    ``cpu_ms`` and ``wall_ms``."""
    from kcpmpc.perception import Perception

    class Timed(Perception):
        def __init__(self):
            super().__init__()
            self.cpu_ms, self.wall_ms = [], []

        def update(self, scan):
            cpu = time.thread_time()
            out = super().update(scan)
            self.cpu_ms.append(1e3 * (time.thread_time() - cpu))
            self.wall_ms.append(self.elapsed_ms)
            return out

    return Timed()


def timed_controller(cpu_ms: list):
    """A controller factory: the ``rg`` controller, each step's thread CPU time [ms] appended to
    ``cpu_ms``."""
    from kcpmpc.control import make_controller

    def factory(scenario, model, **options):
        inner = make_controller("rg", scenario, model, **options)

        class Timed:
            def __getattr__(self, name):
                return getattr(inner, name)

            def reset(self):
                inner.reset()

            def step(self, observation):
                cpu = time.thread_time()
                out = inner.step(observation)
                cpu_ms.append(1e3 * (time.thread_time() - cpu))
                return out

        return Timed()

    return factory


def closed_loop(spec: tuple, seed: int, max_steps) -> dict:
    from kcpmpc.control import register_controller, run_perceived, run_scenario
    from kcpmpc.pipeline import margin_for

    C.quiet_logs()
    scenario = C.build_scenario(spec)
    model, cal = C.model_for(scenario, confidence=CONFIDENCE)
    delta = margin_for(cal, CONFIDENCE)
    out = {"scenario": scenario.name}
    truth = run_scenario(scenario, model, "rg", delta=delta, confidence=CONFIDENCE, seed=seed,
                         max_steps=max_steps)
    control_cpu: list = []
    register_controller("rg-timed", timed_controller(control_cpu), replace=True)
    perception = timed_perception()
    lidar, record = run_perceived(scenario, model, "rg-timed", delta=delta, confidence=CONFIDENCE,
                                  seed=seed, max_steps=max_steps, perception=perception)
    cbf = run_scenario(scenario, None, "cbf", seed=seed, max_steps=max_steps)
    for name, res in (("truth", truth), ("lidar", lidar), ("cbf_truth", cbf)):
        d = res.to_dict()
        out[name] = {k: d[k] for k in ("reached_all", "collision_steps", "min_clearance", "time_s")}
        out[name]["step_ms"] = d["step_ms"]["median"]
    out["lidar"]["collision_at"] = (np.flatnonzero(np.asarray(lidar.clearance)[1:] < 0) + 1).tolist()
    out["lidar"]["perception_ms"] = record["perception_ms"]["median"]
    out["lidar"]["tracks_max"] = max(record["tracks_per_step"])
    # the whole step: the perception of the scan a step acts on, then the control step
    steps = len(lidar.step_ms)
    whole_cpu = np.asarray(perception.cpu_ms[:steps]) + np.asarray(control_cpu[:steps])
    out["lidar"]["perception_cpu_ms"] = float(np.median(perception.cpu_ms))
    out["lidar"]["control_cpu_ms"] = float(np.median(control_cpu))
    out["lidar"]["whole_step_cpu_ms"] = float(np.median(whole_cpu))
    out["lidar"]["whole_step_cpu_p95_ms"] = float(np.percentile(whole_cpu, 95))
    out["lidar"]["whole_step_cpu_all_ms"] = whole_cpu.tolist()
    out["lidar"]["whole_step_ms"] = float(np.median(np.asarray(perception.wall_ms[:steps]) + np.asarray(lidar.step_ms)))
    return out


def scan_figure(seed: int):
    """The figure of one step: the first world's true obstacles (grey), a 360-beam scan from the
    start (its returns coloured by cluster), the convex obstacles perceived (red), and the MPC's
    half-spaces a'p + c >= 0 of each perceived obstacle at the robot's position (dashed: the
    separating lines of the convex feasible set, ``Obstacle.halfspaces``, one per convex piece,
    whose safe side the QP keeps its plan on, tightened by the margin). Returns (figure, the
    scan's ``Perceived``, the half-spaces' rows (R, 3): a, c)."""
    import matplotlib.pyplot as plt

    from kcpmpc.perception import scan_obstacles
    from kcpmpc.world import Lidar

    s = perception_world(seed, 0)
    p = s.start_position
    scan = Lidar().scan(s.obstacles, [*p, 0.0], 0.0, np.random.default_rng(seed))
    seen = scan_obstacles(scan)
    fig, ax = plt.subplots(figsize=(6, 6))
    for ob in s.obstacles:
        ax.add_patch(ob.patch(0.0, facecolor="0.85", edgecolor="0.5"))
    seg = seen.segments
    ax.scatter(*seg.points.T, c=seg.labels, cmap="tab20", s=6, zorder=3)
    rows = []
    for ob in seen.obstacles:
        ax.add_patch(ob.patch(0.0, fill=False, edgecolor="tab:red", lw=1.2, zorder=4))
        A, c = ob.halfspaces(p)
        for a, ci in zip(A, c):
            foot = p - (a @ p + ci) * a   # the line's point nearest the robot
            ax.axline(tuple(foot), tuple(foot + [-a[1], a[0]]), color="tab:blue", lw=0.7, ls="--", zorder=2)
            rows.append([*a, ci])
    ax.plot(*p, "k^")
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_title("a 360-beam scan: clusters (colours), convex obstacles (red),\n"
                 "the MPC's half-spaces at the robot (dashed blue)")
    return fig, seen, np.array(rows).reshape(-1, 3)


def figure(seed: int, path: str) -> None:
    fig, _, _ = scan_figure(seed)
    C.save_figure(fig, path)


def main(argv=None) -> int:
    args = C.finish_args(C.parser("perception", __doc__), argv)
    C.quiet_logs()
    n_worlds, n_tasks = (3, 2) if args.quick else (20, 20)
    timing = [time_perception(args.seed, i) for i in range(n_worlds)]
    load = os.getloadavg()
    ms = np.concatenate([t["perception_ms"] for t in timing])
    cpu = np.concatenate([t["cpu_ms"] for t in timing])
    specs = C.scenario_specs([], n_tasks, args.seed)
    C.pretrain(specs, jobs=args.jobs, confidences=[CONFIDENCE])
    runs = C.parallel_map(closed_loop, [(spec, args.seed, 150 if args.quick else None) for spec in specs],
                          args.jobs, desc="truth vs lidar")
    table = {}
    for name in ("truth", "lidar", "cbf_truth"):
        rows = [r[name] for r in runs]
        table[name] = {"reached": C.rate(sum(r["reached_all"] for r in rows), len(rows)),
                       "collision_steps": int(sum(r["collision_steps"] for r in rows)),
                       "min_clearance": C.summary(r["min_clearance"] for r in rows),
                       "time_s": C.summary(r["time_s"] for r in rows if r["reached_all"]),
                       "step_ms_median": float(np.median([r["step_ms"] for r in rows]))}
    for key in ("perception_ms", "perception_cpu_ms", "control_cpu_ms", "whole_step_cpu_ms", "whole_step_ms"):
        table["lidar"][f"{key}_median"] = float(np.median([r["lidar"][key] for r in runs]))
    pooled = np.concatenate([r["lidar"].pop("whole_step_cpu_all_ms") for r in runs])
    table["lidar"]["whole_step_cpu_ms_pooled"] = {"steps": int(len(pooled)), "median": float(np.median(pooled)),
                                                  "p95": float(np.percentile(pooled, 95))}
    tight = np.array([t for e in timing for t in e.pop("tightness")], dtype=float).reshape(-1, 2)
    out = {"benchmark": "perception", "quick": bool(args.quick), "seed": args.seed,
           "perception": {"scans": int(len(ms)), "beams": 360, "median_ms": float(np.median(ms)),
                          "p95_ms": float(np.percentile(ms, 95)), "cpu_median_ms": float(np.median(cpu)),
                          "cpu_p95_ms": float(np.percentile(cpu, 95)), "load_average": list(load),
                          "cores": os.cpu_count()},
           "closed_loop_load_average": list(os.getloadavg()),
           "outlines": {"objects": int(len(tight)), "contain_grown_hull": int(tight[:, 1].sum()),
                        "area_over_grown_hull": {"median": float(np.median(tight[:, 0])),
                                                 "p90": float(np.percentile(tight[:, 0], 90)),
                                                 "max": float(tight[:, 0].max())}},
           "closed_loop": table, "runs": runs, "episodes": timing}
    print(f"perception: {len(ms)} scans of 360 beams, median {np.median(ms):.3f} ms, p95 "
          f"{np.percentile(ms, 95):.3f} ms wall; its thread's CPU time median {np.median(cpu):.3f} ms "
          f"(load average {load[0]:.1f} on {os.cpu_count()} cores)")
    o = out["outlines"]
    print(f"outlines: {o['contain_grown_hull']}/{o['objects']} contain their cluster's grown hull; area over it "
          f"median {o['area_over_grown_hull']['median']:.3f}, p90 {o['area_over_grown_hull']['p90']:.3f}")
    w = table["lidar"]
    print(f"the whole step from the lidar (perception, then the control step): median over the runs of each "
          f"run's median {w['whole_step_cpu_ms_median']:.3f} ms CPU (perception {w['perception_cpu_ms_median']:.3f}, "
          f"control {w['control_cpu_ms_median']:.3f}), {w['whole_step_ms_median']:.3f} ms wall; over all "
          f"{w['whole_step_cpu_ms_pooled']['steps']} steps median {w['whole_step_cpu_ms_pooled']['median']:.3f}, "
          f"p95 {w['whole_step_cpu_ms_pooled']['p95']:.3f} ms CPU")
    C.print_table([{"obstacles": k, "reached": f"{v['reached']['k']}/{v['reached']['n']}",
                    "collisions": v["collision_steps"], "min_clear": v["min_clearance"]["min"],
                    "step_ms": v["step_ms_median"]} for k, v in table.items()],
                  ["obstacles", "reached", "collisions", "min_clear", "step_ms"])
    C.write_json(args.json, out)
    figure(args.seed, args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(C.script_main(main))
