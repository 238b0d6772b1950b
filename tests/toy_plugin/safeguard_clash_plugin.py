"""A broken third-party plugin: it registers a name the reference set already uses."""

from safeguard_core import hookimpl


class Clash:
    pass


@hookimpl
def safeguard_register_dynamics(register):
    register("dubins", Clash)
