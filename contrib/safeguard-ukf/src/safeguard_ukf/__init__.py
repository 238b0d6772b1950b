"""safeguard-ukf: an unscented Kalman filter for safeguard-core, shipped as a third-party plugin distribution.

Component (entry-point group ``safeguard``): estimator ``ukf`` (:class:`safeguard_ukf.ukf.UKF`), with the
one-robot wrapper :class:`safeguard_ukf.ukf.RuntimeUKF`. It serves any dynamics/sensor pair through their
interfaces (``step``, ``h``, ``difference``, ``overbounded_R``); use it in a scenario with
``[estimator] plugin = "ukf"``.
"""

__version__ = "0.1.0"
