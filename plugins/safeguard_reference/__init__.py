"""The reference plugin set of safeguard-core (the paper's rover stack).

Each module is its own entry point in the ``safeguard`` group, loaded exactly like a third-party plugin:
``dynamics`` (dubins), ``sensor`` (pose), ``beacons`` (beacons), ``ekf``, ``lqr``, ``sets`` (probzonotope,
zonotope, gaussian), ``checkers`` (exact, fcl), ``planner`` (ppo), ``samplers`` (random, cem).
"""
