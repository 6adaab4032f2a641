"""A differential-drive robot commanded by its wheel speeds, as a kcpmpc system.

State (x, y, theta), input (omega_left, omega_right) in rad/s. With wheel radius r and track
(distance between the wheels) b, the body speeds are v = r (omega_r + omega_l) / 2 and
omega = r (omega_r - omega_l) / b, integrated by forward Euler:
x+ = x + dt v cos theta, y+ = y + dt v sin theta, theta+ = theta + dt omega.
"""
from kcpmpc.world.systems import System

__all__ = ["DiffDrive"]


class DiffDrive(System):
    name = "diffdrive"
    state_names = ("x", "y", "theta")
    input_names = ("omega_left", "omega_right")
    position_indices = (0, 1)
    angle_indices = (2,)
    default_u_lower = (-20.0, -20.0)   # rad/s: 1 m/s at the rim of a 5 cm wheel
    default_u_upper = (20.0, 20.0)
    sample_lower = (-3.0, -3.0, -3.14159)
    sample_upper = (3.0, 3.0, 3.14159)

    def __init__(self, dt=0.1, wheel_radius=0.05, track=0.3, u_lower=None, u_upper=None):
        super().__init__(dt, u_lower, u_upper)
        self.wheel_radius = float(wheel_radius)
        self.track = float(track)
        if not (self.wheel_radius > 0 and self.track > 0):
            raise ValueError(f"wheel_radius and track must be > 0, got {wheel_radius} and {track}")

    def dynamics(self, x, u, m):
        # written once against the math namespace m: numpy for the step, CasADi for casadi_step
        px, py, th = x
        wl, wr = u
        v = self.wheel_radius * (wr + wl) / 2
        w = self.wheel_radius * (wr - wl) / self.track
        return [px + self.dt * v * m.cos(th), py + self.dt * v * m.sin(th), th + self.dt * w]
