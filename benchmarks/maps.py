"""Occupancy-grid maps: the convex cover of the blocked cells and the per-step query of the pieces.

For each map (the shipped ROS map ``kcpmpc/examples/maps/cave.yaml`` and random maps: Gaussian-
smoothed noise thresholded, seeded, of 100 x 100 to 400 x 400 cells at 0.1 m): its cells, the
blocked fraction, the number of convex pieces (``OccupancyMap.pieces``) and the time to build
them (once per map), the area the pieces cover over the blocked area (their union, shapely), and
the wall time of ``pieces_near`` at ``QUERIES`` random free points with a 3 m radius (the
per-step cost of ``MapPlant``): median and p95, with the pieces returned. At ``CHECKS`` of the
points every blocked cell within the radius is checked to lie in a returned piece (shapely).

``--quick``: the cave map and one random map, 200 queries. The figure: the cave map, its pieces
and one query.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

from kcpmpc.app import experiments as C

RADIUS = 3.0
QUERIES = 1000
CHECKS = 20
EXAMPLES = Path(__file__).resolve().parents[1] / "kcpmpc" / "examples"


def random_map(seed: int, n: int):
    from scipy import ndimage
    from kcpmpc.world import OccupancyMap

    g = ndimage.gaussian_filter(np.random.default_rng([seed, n]).normal(size=(n, n)), 4.0)
    return OccupancyMap(np.where(g > 0.5 * g.std(), 1, 0), 0.1, [0.0, 0.0])


def measure(name: str, m, seed: int, queries: int) -> dict:
    import shapely

    t0 = time.perf_counter()
    pieces = m.pieces
    build = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    P = rng.uniform(m.origin, m.upper, size=(4 * queries, 2))
    P = P[m.signed_distance(P) > 0][:queries]
    ms, counts = [], []
    for p in P:
        t0 = time.perf_counter()
        near = m.pieces_near(p, RADIUS)
        ms.append(1e3 * (time.perf_counter() - t0))
        counts.append(len(near))
    squares = shapely.box(*m.cell_boxes(np.argwhere(m.blocked)).T)
    union = shapely.union_all([shapely.Polygon(q.vertices) for q in pieces])
    covered = 0
    for p in P[:CHECKS]:
        near = shapely.union_all([shapely.Polygon(q.vertices) for q in m.pieces_near(p, RADIUS)]).buffer(1e-9)
        within = squares[shapely.distance(squares, shapely.Point(p)) <= RADIUS]
        covered += int(shapely.covers(near, within).all())
    blocked_area = float(m.blocked.sum()) * m.resolution ** 2
    return {"map": name, "cells": int(m.blocked.size), "blocked": float(m.blocked.mean()),
            "pieces": len(pieces), "build_s": build, "cover_ratio": float(union.area / blocked_area),
            "query_ms_median": float(np.median(ms)), "query_ms_p95": float(np.percentile(ms, 95)),
            "pieces_per_query_median": float(np.median(counts)),
            "coverage_checks": f"{covered}/{min(CHECKS, len(P))}"}


def figure(path: str) -> None:
    import matplotlib.pyplot as plt
    from kcpmpc.world import read_map_yaml

    m = read_map_yaml(EXAMPLES / "maps" / "cave.yaml")
    fig, ax = plt.subplots(figsize=(7, 5))
    ax.imshow(m.blocked.T, origin="lower", cmap="Greys", extent=[m.origin[0], m.upper[0], m.origin[1], m.upper[1]])
    for q in m.pieces:
        ax.add_patch(q.patch(0.0, fill=False, edgecolor="tab:red", lw=0.8))
    p = np.array([3.0, 2.0])
    for q in m.pieces_near(p, 1.0):
        ax.add_patch(q.patch(0.0, facecolor="tab:orange", alpha=0.5))
    ax.add_patch(plt.Circle(tuple(p), 1.0, fill=False, ls="--"))
    ax.plot(*p, "k^")
    ax.set_title("blocked cells, convex pieces (red), pieces within 1 m (orange)")
    C.save_figure(fig, path)


def main(argv=None) -> int:
    args = C.finish_args(C.parser("maps", __doc__), argv)
    from kcpmpc.world import read_map_yaml

    queries = 200 if args.quick else QUERIES
    maps = [("cave (ROS map)", read_map_yaml(EXAMPLES / "maps" / "cave.yaml"))]
    sizes = (100,) if args.quick else (100, 200, 400)
    maps += [(f"random {n} x {n}", random_map(args.seed, n)) for n in sizes]
    rows = [measure(name, m, args.seed, queries) for name, m in maps]
    out = {"benchmark": "maps", "quick": bool(args.quick), "seed": args.seed, "radius": RADIUS,
           "load_average": list(os.getloadavg()), "cores": os.cpu_count(), "maps": rows}
    C.print_table(rows, ["map", "cells", "blocked", "pieces", "build_s", "cover_ratio", "query_ms_median",
                         "query_ms_p95", "pieces_per_query_median", "coverage_checks"])
    C.write_json(args.json, out)
    figure(args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(C.script_main(main))
