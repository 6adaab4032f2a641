"""Two more robots of the example package: a double integrator with a speed limit and a car
commanded by speed and steering angle.

``DoubleIntegrator`` (``dint``): state (x, y, vx, vy), input (ax, ay) in m/s^2; each speed
saturates at ``max_speed``: v+ = clip(v + dt a, -max_speed, max_speed), p+ = p + dt v. It
declares the limit as ``state_limits`` (the MPC keeps its planned speeds within it) and brakes
as its stop input. Its input moves the position only from the second step on, which kcpmpc
reads off the learned model (``kcpmpc.models.input_delay``) and answers with the horizon-wise
margins.

``Car`` (``carlike``): state (x, y, theta), input (speed, steering angle), kinematic bicycle
theta+ = theta + dt v tan(delta) / wheelbase. It declares its turning radius and signed speed
range, so kcpmpc plans paths it can drive (``kcpmpc.planning.car_reference``).
"""
import numpy as np

from kcpmpc.world.systems import System, steering_radius

__all__ = ["DoubleIntegrator", "Car"]


class DoubleIntegrator(System):
    name = "dint"
    state_names = ("x", "y", "vx", "vy")
    input_names = ("ax", "ay")
    position_indices = (0, 1)
    default_u_lower = (-1.0, -1.0)   # m/s^2
    default_u_upper = (1.0, 1.0)
    sample_lower = (-3.0, -3.0, -1.0, -1.0)
    sample_upper = (3.0, 3.0, 1.0, 1.0)

    def __init__(self, dt=0.1, max_speed=1.0, u_lower=None, u_upper=None):
        super().__init__(dt, u_lower, u_upper)
        self.max_speed = float(max_speed)
        if not self.max_speed > 0:
            raise ValueError(f"max_speed must be > 0, got {max_speed}")
        # an instance's own limits (they follow its parameter)
        self.state_limits = {"vx": (-self.max_speed, self.max_speed), "vy": (-self.max_speed, self.max_speed)}

    def dynamics(self, x, u, m):
        px, py, vx, vy = x
        ax, ay = u
        dt, s = self.dt, self.max_speed
        return [px + dt * vx, py + dt * vy, m.clip(vx + dt * ax, -s, s), m.clip(vy + dt * ay, -s, s)]

    def stop_input(self, x):
        # the braking acceleration that stops each axis in one step, within the bounds
        return np.clip(-np.asarray(x, float)[2:4] / self.dt, self.u_lower, self.u_upper)


class Car(System):
    name = "carlike"
    state_names = ("x", "y", "theta")
    input_names = ("speed", "steer")
    position_indices = (0, 1)
    angle_indices = (2,)
    heading_index = 2                 # the direction of travel
    default_u_lower = (-0.5, -0.5)    # m/s (reversing), rad
    default_u_upper = (1.0, 0.5)
    sample_lower = (-3.0, -3.0, -3.14159)
    sample_upper = (3.0, 3.0, 3.14159)

    def __init__(self, dt=0.1, wheelbase=0.3, u_lower=None, u_upper=None):
        super().__init__(dt, u_lower, u_upper)
        self.wheelbase = float(wheelbase)
        if not self.wheelbase > 0:
            raise ValueError(f"wheelbase must be > 0, got {wheelbase}")

    def dynamics(self, x, u, m):
        px, py, th = x
        v, d = u
        return [px + self.dt * v * m.cos(th), py + self.dt * v * m.sin(th),
                th + self.dt * v * m.tan(d) / self.wheelbase]

    @property
    def turning_radius(self):
        return steering_radius(self.wheelbase, min(-self.u_lower[1], self.u_upper[1]))

    @property
    def speed_range(self):
        return float(self.u_lower[0]), float(self.u_upper[0])
