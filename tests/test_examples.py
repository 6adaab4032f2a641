"""Every shipped example, as a user runs it: the default model for its system, dt, disturbance,
radius and workspace, calibrated in closed loop at the margin it deploys, the reference generator +
QP at confidence 0.98. All targets reached, no collision step, and the run says it ended there."""
import pytest

from kcpmpc.world.scenario import example_path, list_examples, load_scenario
from kcpmpc.pipeline.calibration import default_model, margin_for
from kcpmpc.control.controllers import run_scenario

# every shipped example from a default model trained and calibrated from scratch, and closed loops
pytestmark = pytest.mark.slow


@pytest.mark.parametrize("name", list_examples())
def test_example_reaches_all_targets_without_collision(name):
    scenario = load_scenario(example_path(name))
    model, calibration = default_model(scenario, progress=False, confidence=0.98)
    result = run_scenario(scenario, model, "rg", delta=margin_for(calibration, 0.98),
                          confidence=0.98, seed=0)
    assert result.reached_all, f"{name}: reached {result.targets_reached} of {len(scenario.targets)}"
    assert result.collision_steps == 0, f"{name}: min clearance {result.min_clearance:.3f} m"
    assert result.solver_failures == 0
    assert result.termination == "reached"


@pytest.mark.parametrize("solver", ["osqp", "piqp"])
@pytest.mark.parametrize("name", ["dynamic_sequence", "u_trap", "bicycle"])
def test_other_qp_backends_reach_the_targets_too(name, solver):
    """The other QP back-ends on a few examples (the model and margin calibrated with the
    default back-end at the deployed margin for 0.98, as a user switching ``--qp-solver`` gets
    them from ``kcpmpc run``: the cached model of ``test_example_reaches_all_targets_without_collision``)."""
    from kcpmpc.control.mpc import MPCSettings
    scenario = load_scenario(example_path(name))
    model, calibration = default_model(scenario, progress=False, confidence=0.98)
    result = run_scenario(scenario, model, "rg", delta=margin_for(calibration, 0.98),
                          confidence=0.98, seed=0, settings=MPCSettings(solver=solver))
    assert result.reached_all, f"{name}/{solver}: reached {result.targets_reached}"
    assert result.collision_steps == 0, f"{name}/{solver}: min clearance {result.min_clearance:.3f} m"
    assert result.solver_failures == 0


def test_examples_cover_the_named_kinds():
    names = set(list_examples())
    assert {"single_obstacle", "dynamic_sequence", "reversed_heading", "gap", "wall_opening",
            "crossing", "head_on", "symmetric", "robot_radius", "tight_workspace", "dt_005",
            "dense_static", "noisy_crossing", "corridor", "bicycle", "u_trap", "fast_head_on",
            "moving_polygon"} <= names


#: quick MLP training: the least-squares refit of A, B and H on the learned features after the
#: epochs makes a short training enough in closed loop
QUICK_MLP = {"mlp-bilinear": {"hidden": (16, 16), "epochs": 5, "window": 5}}


@pytest.mark.parametrize("name", ["dynamic_sequence", "dt_005", "bicycle"])
def test_mlp_bilinear_reaches_the_examples_without_collision(name):
    """The MLP encoder with the bilinear input coupling (the linear-in-u MLP reached none of the
    examples): its default model per scenario class, calibrated on 4 closed-loop runs, on one
    example of each kind it must handle (movers, another control period, a car). Every unicycle
    example and the car, per lift, is ``benchmarks/lifts.py``'s sweep (docs/results/lifts.md)."""
    scenario = load_scenario(example_path(name))
    model, calibration = default_model(scenario, lift="mlp-bilinear", n_calibration=4,
                                       progress=False, options=QUICK_MLP)
    assert model.kind == "mlp-bilinear"
    result = run_scenario(scenario, model, "rg", delta=margin_for(calibration, 0.98),
                          confidence=0.98, seed=0)
    assert result.reached_all, f"{name}: reached {result.targets_reached} of {len(scenario.targets)}"
    assert result.collision_steps == 0, f"{name}: min clearance {result.min_clearance:.3f} m"
