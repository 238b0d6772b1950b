"""A tiny third-party plugin used by the tests: it is installed as its own distribution (dist-info with
entry points) and must be discovered exactly like the reference plugins."""

import numpy as np

from safeguard_core import hookimpl


class ToyDynamics:
    """A 1-D integrator; enough to be built from a scenario."""

    def __init__(self, dt: float = 0.1, gain: float = 1.0):
        if dt <= 0:
            from safeguard_core import InputError

            raise InputError(f"dt: expected a positive number, got {dt}")
        self.dt, self.gain = dt, gain

    def step(self, x, u):
        return np.asarray(x) + self.dt * self.gain * np.asarray(u)


@hookimpl
def safeguard_register_dynamics(register):
    register("toy", ToyDynamics)
