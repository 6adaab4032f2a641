"""Why IR-SIM's usage/20path_planning world cannot be run clean as written, in figures: IR-SIM's
own geometry of its map (the union of the occupied cells' squares, ``ObstacleMap``'s outline)
against its 0.3 m disc robot, with shapely.

Printed: the start's and the goal's distance to the occupied squares; the nearest position to
the goal where the disc is clear (the free space is the box less the squares grown by the
radius, 64 segments a quarter circle) and IR-SIM's ``is_collision`` there; the number of pieces
of the disc's free space and whether the start's and the goal's are one; the largest radius
whose start and goal share a piece (bisection). The world file is IR-SIM's, as
``tests/test_irsim_maps.py`` writes it (``PATH_PLANNING``).

    python benchmarks/path_planning_check.py
"""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np
import shapely
import shapely.affinity
import yaml
from shapely.ops import nearest_points

HERE = Path(__file__).resolve().parent   # not on the path: its irsim.py is not IR-SIM
sys.path = [p for p in sys.path if Path(p or ".").resolve() != HERE]
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from kcpmpc.integrations.irsim import make_env  # noqa: E402
from test_irsim_maps import PATH_PLANNING  # noqa: E402


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "path_planning.yaml"
        path.write_text(yaml.safe_dump(PATH_PLANNING))
        env = make_env(path, seed=0)
    robot = env.robot_list[0]
    grid_map = next(o for o in env.obstacle_list if o.shape == "map")
    res = grid_map.grid_reso[:, 0]
    lo = np.argwhere(grid_map.grid_map > 50) * res
    cells = shapely.union_all(shapely.box(lo[:, 0], lo[:, 1], lo[:, 0] + res[0], lo[:, 1] + res[1]))
    box = shapely.box(0, 0, PATH_PLANNING["world"]["width"], PATH_PLANNING["world"]["height"])
    radius = PATH_PLANNING["robot"][0]["shape"]["radius"]
    start, goal = shapely.Point(*PATH_PLANNING["robot"][0]["state"][:2]), shapely.Point(*PATH_PLANNING["robot"][0]["goal"][:2])
    print(f"occupied cells {len(lo)} of {grid_map.grid_map.size} ({res[0]:g} m); disc radius {radius}; "
          f"goal threshold {robot.goal_threshold} ({robot.arrive_mode})")
    print(f"start {list(start.coords)[0]}: {shapely.distance(start, cells):.3f} m from the occupied squares")
    print(f"goal {list(goal.coords)[0]}: {shapely.distance(goal, cells):.3f} m from the occupied squares")

    def free(r: float, segments: int = 64):
        return box.buffer(-r).difference(cells.buffer(r, quad_segs=segments))

    space = free(radius)
    near = nearest_points(goal, space)[1]
    body = shapely.affinity.translate(robot.geometry, near.x - robot.geometry.centroid.x,
                                      near.y - robot.geometry.centroid.y)
    print(f"nearest clear position to the goal: {shapely.distance(goal, space):.4f} m away "
          f"(IR-SIM's is_collision there: {grid_map.is_collision(body)})")
    parts = list(getattr(space, "geoms", [space]))

    def piece(p):
        return min(range(len(parts)), key=lambda i: parts[i].distance(p))

    areas = sorted((g.area for g in parts), reverse=True)
    print(f"free space of the disc: {len(parts)} pieces, largest {areas[0]:.2f} m^2, "
          f"start's and goal's the same: {piece(start) == piece(goal)}")

    def connected(r: float) -> bool:
        sp = free(r, 16)
        ps = list(getattr(sp, "geoms", [sp]))
        k = min(range(len(ps)), key=lambda i: ps[i].distance(start))
        return ps[k].distance(start) < 1e-9 and ps[k].distance(goal) < 1e-9

    low, high = 0.0, radius
    for _ in range(8):
        mid = 0.5 * (low + high)
        low, high = (mid, high) if connected(mid) else (low, mid)
    print(f"largest disc radius whose start and goal share a piece: {low:.3f} - {high:.3f} m")


if __name__ == "__main__":
    main()
