"""safeguard-quadrotor: a 3-D quadrotor for safeguard-core, shipped as a third-party plugin distribution.

Components (entry-point group ``safeguard``): dynamics ``quadrotor``, sensor ``gnss-imu``, task
``quadrotor-forest``, and the named scenario ``quadrotor`` (which uses the reference ``ekf``, ``lqr``,
``probzonotope``, ``exact`` and ``ppo`` with the weights shipped in ``weights/``).
"""

__version__ = "0.1.0"
