"""The PyBullet racecar's body footprint (kcpmpc.integrations.bullet): the rectangle of its links
against shapely's union of their bounding boxes, its covering discs against the body, the box
judge of a car's rectangle against shapely's distance to the workspace's boundary, and the
footprint carried by the scenario and the closed-loop calibration's tasks."""
import dataclasses
import math

import numpy as np
import pytest

pytest.importorskip("pybullet")
shapely = pytest.importorskip("shapely")

from kcpmpc.integrations.bullet import BulletPlant, bullet_system, registered_systems  # noqa: E402
from kcpmpc.integrations.bullet_run import bullet_scenario, robot_footprint, robot_radius  # noqa: E402
from kcpmpc.pipeline import calibration_task  # noqa: E402
from kcpmpc.pipeline import calibration  # noqa: E402
from kcpmpc.pipeline.calibration import training_scenarios  # noqa: E402
from kcpmpc.world import Workspace, example_path, load_scenario  # noqa: E402
from bullet_links import link_boxes  # noqa: E402


@pytest.fixture(scope="module")
def car():
    plant = BulletPlant(bullet_system("racecar"))
    plant.reset(np.zeros(plant.system.n_x))
    yield plant
    plant.close()


def test_body_footprint_is_the_links_rectangle_and_its_discs_cover_it(car):
    foot = car.body_footprint
    links = link_boxes(car)
    rect = shapely.Polygon(foot.outline([0.0, 0.0, 0.0]))
    # the smallest such rectangle about the heading's axis: it contains the links and touches them
    assert rect.buffer(1e-9).contains(links)
    lo_x, lo_y, hi_x, hi_y = links.bounds
    assert foot.length == pytest.approx(hi_x - lo_x) and foot.width == pytest.approx(2 * max(-lo_y, hi_y))
    assert foot.offset > 0.05   # the base is the rear axle: the body lies ahead of it
    discs = shapely.union_all([shapely.Point(*c).buffer(foot.disc_radius, 512)
                               for c in foot.centres(np.zeros(3))])
    assert discs.buffer(1e-3).contains(rect)
    assert foot.disc_radius < 0.5 * car.radius   # far smaller than the bounding disc


@pytest.mark.parametrize("pose", [(2.62, -0.4, 0.3), (-2.7, 2.6, 2.4), (0.0, 0.0, -1.0)])
def test_box_judge_of_a_car_is_its_rectangle_in_the_workspace(pose):
    system = bullet_system("racecar")
    box = Workspace([-3.0, -3.0], [3.0, 3.0])
    plant = BulletPlant(system, workspace=box, footprint=BulletPlant(system).body_footprint)
    x0 = np.zeros(system.n_x)
    x0[:3] = pose
    plant.reset(x0)
    rect = shapely.Polygon(plant.footprint.outline(pose))
    inside = shapely.box(-3.0, -3.0, 3.0, 3.0)
    expected = inside.exterior.distance(rect) if inside.contains(rect) else -rect.difference(inside).hausdorff_distance(
        inside.exterior)
    assert plant.clearance()[1] == pytest.approx(expected, abs=1e-3)
    # without a footprint: the bounding disc about the base
    disc = BulletPlant(system, workspace=box)
    disc.reset(x0)
    assert disc.clearance()[1] == pytest.approx(box.signed_distance(np.array(pose[:2]), disc.radius), abs=1e-3)
    plant.close()
    disc.close()


def test_scenario_and_calibration_tasks_carry_the_cars_footprint(monkeypatch):
    monkeypatch.setattr(calibration, "code_fingerprint", lambda: "code")   # the package's digest: not the point
    base = load_scenario(example_path("dynamic_sequence"))
    car, husky = bullet_scenario(base, "racecar"), bullet_scenario(base, "husky")
    assert husky.footprint is None and car.footprint == robot_footprint(car.system)
    assert car.agent_radius == pytest.approx(robot_radius(car.system))
    assert car.footprint.disc_radius < car.agent_radius
    with registered_systems():
        tasks = training_scenarios(car, 3, seed=5)
    assert all(t.footprint == car.footprint for t in tasks)
    # the calibration's cache key names the body: a disc robot's calibration is not reused
    disc = dataclasses.replace(car, footprint=None)
    assert calibration_task(car)["footprint"] == car.footprint.to_dict()
    assert "footprint" not in calibration_task(disc)
    assert BulletPlant.from_scenario(car).footprint == car.footprint
    assert math.isfinite(car.footprint.disc_radius)
