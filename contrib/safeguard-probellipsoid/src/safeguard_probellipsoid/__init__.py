"""safeguard-probellipsoid: a probabilistic-ellipsoid set type for safeguard-core, shipped as a third-party plugin
distribution — the worked example of a set type that is not a zonotope (docs/kinds/set-type.md).

Component (entry-point group ``safeguard``): set type ``probellipsoid``
(:class:`safeguard_probellipsoid.sets.ProbEllipsoid`): ``c ⊕ Ell(Q_1) ⊕ … ⊕ Ell(Q_k) ⊕ N(0, Σ)``. Use it in a
scenario with ``[set_type] plugin = "probellipsoid"``.
"""

__version__ = "0.1.0"
