"""A user's robot controlled within its limits (issue 22): the lifted input found by the system's
class, not its name; input-rate limits over the horizon; state limits tightened by the calibrated
error of each state."""
import numpy as np
import pytest

from kcpmpc.models import Dictionary, lifted_input, make_model
from kcpmpc.world import System, Unicycle, register_system, unregister_system


class PluginCar(System):
    """A user's car commanded by speed and steering angle, named as kcpmpc once named IR-SIM's car."""

    name = "ackermann"
    state_names = ("x", "y", "theta")
    input_names = ("speed", "steer")
    angle_indices = (2,)
    default_u_lower, default_u_upper = (-0.5, -0.5), (1.0, 0.5)

    def dynamics(self, x, u, m):
        return [x[0] + self.dt * u[0] * m.cos(x[2]), x[1] + self.dt * u[0] * m.sin(x[2]),
                x[2] + self.dt * u[0] * m.tan(u[1]) / 0.3]


def test_the_lifted_input_goes_by_the_system_class_not_its_name():
    """A plugin system called ``ackermann`` (or ``unicycle``) gets the raw input, not the
    dictionary of kcpmpc's (or IR-SIM's) system of that name; kcpmpc's own classes and their
    subclasses keep theirs, and a registration by name is kept by the named class."""
    register_system("ackermann", PluginCar)
    try:
        car = PluginCar()
        assert lifted_input(car) == (None, 1)
        model = make_model("bilinear", car, 11)
        assert model.inputs is None and model.input_degree == 1
        impostor = type("Impostor", (PluginCar,), {"name": "unicycle"})()
        assert lifted_input(impostor) == (None, 1)
        assert lifted_input(Unicycle()) == (None, 2)
        assert lifted_input(type("MyUnicycle", (Unicycle,), {"name": "mine"})()) == (None, 2)
        from kcpmpc.models import INPUT_DICTIONARIES, register_input_dictionary
        try:
            register_input_dictionary("ackermann", lambda: (None, 3))
            assert lifted_input(car) == (None, 3) and lifted_input(impostor) == (None, 3)  # a subclass
            assert lifted_input(Unicycle()) == (None, 2)
        finally:
            INPUT_DICTIONARIES.pop(PluginCar, None)
        with pytest.raises(ValueError, match="expected a System subclass or a system's name"):
            register_input_dictionary(3, lambda: (None, 1))
    finally:
        unregister_system("ackermann")


def test_irsim_robot_classes_carry_their_lifted_input():
    pytest.importorskip("irsim")
    from kcpmpc.integrations.irsim import irsim_system

    inputs, degree = lifted_input(irsim_system("acker")())
    assert isinstance(inputs, Dictionary) and degree == 2
    assert lifted_input(irsim_system("diff", velocity_state=True)())[1] == 2
    assert lifted_input(irsim_system("diff")()) == (None, 2)
