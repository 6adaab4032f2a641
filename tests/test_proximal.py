"""The MPC's proximal term where it must not hold the robot: a standing robot in a narrow pocket
of a map (the closed loop, ``kcpmpc.control.mapped.run_mapped``)."""
import dataclasses

import numpy as np
import pytest

from kcpmpc.control import mpc as mpc_module
from kcpmpc.control.mapped import run_mapped
from kcpmpc.models.data import collect_random
from kcpmpc.models.lifting import make_model
from kcpmpc.world.occupancy import OccupancyMap
from kcpmpc.world.scenario import parse_scenario

#: a 1.8 x 0.8 m piece of IR-SIM's path_planning map (its seeded Perlin map, 0.1 m cells, the
#: lower-left corner at (1.8, 1.7); top row first, '#' occupied): the robot's way east passes a
#: single blocked cell at (2.9, 2.1), whose face a 0.05 m disc comes to rest against
POCKET = """\
...###......######
...#.........#....
............#.....
...........#......
..................
..................
......#...........
......#...........
"""
ORIGIN = (1.8, 1.7)


def pocket_map() -> OccupancyMap:
    rows = POCKET.splitlines()
    state = np.array([[c == "#" for c in row] for row in rows[::-1]], dtype=int).T  # [i along x, j along y]
    return OccupancyMap(state=state, resolution=0.1, origin=np.array(ORIGIN))


@pytest.fixture(scope="module")
def pocket():
    """IR-SIM's differential-drive robot on the pocket map (speeds within +-1) and a bilinear
    model of it."""
    occupancy = pocket_map()
    scenario = parse_scenario({
        "name": "pocket", "system": {"name": "unicycle", "dt": 0.1}, "start": [2.0, 2.0, 0.0],
        "input_bounds": {"lower": [-1.0, -1.0], "upper": [1.0, 1.0]}, "targets": [[3.4, 2.0]],
        "tolerance": 0.1, "max_steps": 300, "agent_radius": 0.05,
        "workspace": {"lower": list(ORIGIN), "upper": [3.6, 2.5]}})
    scenario = dataclasses.replace(scenario, occupancy=occupancy)
    model = make_model("bilinear", scenario.system, 11).fit_trajectories(collect_random(scenario.system, 60, 40))
    return scenario, model


def test_a_robot_standing_against_a_cell_turns_out_with_the_proximal_term(pocket, monkeypatch):
    """The robot comes to rest with the cell's face ahead and its way on the far side of its
    corner: only a turn in place frees it. The standstill probes (``MPC._step_standstill``) solve
    the problem without the proximal term (the probe is no plan to stay near), and a relaxed probe
    answer is linearised along, not dropped. With the default term the run reaches the target
    with no collision step, as without the term; with the probes damped toward the probe (and
    a relaxed probe dropped) it stood against the cell until the run stalled."""
    scenario, model = pocket
    standstill = mpc_module.MPC._step_standstill
    probes = []

    def counted(self, *args, **kwargs):
        probes[-1] += 1
        return standstill(self, *args, **kwargs)

    monkeypatch.setattr(mpc_module.MPC, "_step_standstill", counted)
    for options in ({}, {"proximal_weight": 0.0}):
        probes.append(0)
        res, _ = run_mapped(dataclasses.replace(scenario, mpc=options), model, "rg", delta=0.01, seed=0)
        assert res.reached_all and res.termination == "reached", options
        assert res.collision_steps == 0 and res.min_clearance >= 0.0
    assert probes[0] > 1   # the default run came to rest on its way (its first step probes too)
