"""Tightness beside coverage (issue #26 item 4): per step the smallest scale ``s_k`` of the set about its centre that
still holds the nominal fraction ``p = erf(m/√2)`` of the rollouts — the ``⌈pN⌉``-th smallest gauge
``g(y) = inf{s > 0 : y − c ∈ s (X − c)}``.

The oracles do not use the code under test: for an axis-aligned box the gauge is ``max_i |y_i − c_i| / h_i`` (``y``
is in ``c + s·box`` exactly when every coordinate is within ``s·h_i`` of ``c_i``), for a ball ``|y − c|₂ / r``; the
quantile is checked on points with hand-chosen gauges; for the reference probabilistic zonotope the defining
property itself is checked with nothing but its ``contains`` (just above ``s_k`` at least ``⌈pN⌉`` rollouts are
inside, just below fewer).
"""

from __future__ import annotations

import json
from math import ceil

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from safeguard_reference.sets import ProbZonotope

from safeguard_core.analysis.coverage import (
    coverage,
    nominal_probability,
    nominal_rank,
    scale_quantile,
    tightness,
)
from safeguard_core.contract.kinds import ProbabilisticSet, wrap_angle
from safeguard_core.contract.plain import to_plain


class Box(ProbabilisticSet):
    """Axis-aligned boxes ``c ± h`` (batch ``(T,)``), the same at every level: an oracle set independent of the
    reference plugin."""

    kind = "box"

    def __init__(self, c, h):
        self.c, self.h = np.asarray(c, dtype=float), np.asarray(h, dtype=float)

    @classmethod
    def from_parts(cls, center, generators=None, covariance=None, **options):
        raise NotImplementedError

    @property
    def dim(self):
        return self.c.shape[-1]

    @property
    def center(self):
        return self.c

    def linear_map(self, M):
        M = np.asarray(M, dtype=float)
        diag = np.diagonal(M, axis1=-2, axis2=-1)
        assert np.array_equal(M, diag[..., :, None] * np.eye(self.dim)), "Box maps only by diagonal matrices"
        return Box(diag * self.c, np.abs(diag) * self.h)

    def minkowski_sum(self, other):
        return Box(self.c + other.c, self.h + other.h)

    def translate(self, v):
        return Box(self.c + v, self.h)

    def reduce(self, order):
        return self

    def project(self, dims):
        return Box(self.c[..., list(dims)], self.h[..., list(dims)])

    def support(self, direction, m):
        d = np.asarray(direction, dtype=float)
        return np.sum(d * self.c, axis=-1) + np.sum(np.abs(d) * self.h, axis=-1)

    def contains(self, points, m):
        return np.all(np.abs(np.asarray(points) - self.c) <= self.h * (1 + 1e-13), axis=-1)

    def confidence_parts(self, m):
        b = np.broadcast_shapes(self.c.shape, self.h.shape)
        c, h = np.broadcast_to(self.c, b), np.broadcast_to(self.h, b)
        return c, h[..., :, None] * np.eye(self.dim), np.zeros(b + (self.dim,))


class Ball(Box):
    """Euclidean balls of radius ``r (T,)`` about ``c``."""

    kind = "ball"

    def __init__(self, c, r):
        self.c, self.r = np.asarray(c, dtype=float), np.asarray(r, dtype=float)

    def linear_map(self, M):
        a = np.asarray(M)[..., 0, 0]
        return Ball(a[..., None] * self.c, np.abs(a) * self.r)

    def translate(self, v):
        return Ball(self.c + v, self.r)

    def support(self, direction, m):
        d = np.asarray(direction, dtype=float)
        return np.sum(d * self.c, axis=-1) + self.r * np.linalg.norm(d, axis=-1)

    def contains(self, points, m):
        return np.linalg.norm(np.asarray(points) - self.c, axis=-1) <= self.r * (1 + 1e-13)

    def confidence_parts(self, m):
        b = np.broadcast_shapes(self.c.shape, self.r.shape + (1,))
        return np.broadcast_to(self.c, b), np.zeros(b + (0,)), self.r[..., None, None] * np.eye(self.dim)


def kth_smallest(values: np.ndarray, p: float) -> np.ndarray:
    """The ``⌈pN⌉``-th smallest along axis 0 (written out here, not the code under test's)."""
    n = values.shape[0]
    k = ceil(p * n)
    return np.sort(values, axis=0)[k - 1]


M3 = 3.0
P3 = nominal_probability(M3)


def test_nominal_rank_is_the_ceiling_of_p_times_n():
    assert nominal_rank(0.5, 10) == 5  # p·N an integer: that many, not one more
    assert nominal_rank(0.51, 10) == 6
    assert nominal_rank(P3, 2000) == 1995  # 0.9973 · 2000 = 1994.6
    assert nominal_rank(1.0, 7) == 7 and nominal_rank(0.0, 7) == 1  # at least one rollout, at most all


@pytest.mark.parametrize("m, expected", [(0.5, 0.4), (1.0, 0.7), (2.0, 1.0), (3.0, 1.0)])
def test_the_quantile_of_hand_built_gauges(m, expected):
    """Ten rollouts at ±0.1, ±0.2, ..., ±1.0 from the centre of a 1-D box of half-width 1 have gauges 0.1 .. 1.0;
    ``⌈pN⌉`` for m = 0.5, 1, 2, 3 is 4, 7, 10, 10 (p = 0.383, 0.683, 0.954, 0.997)."""
    signs = np.where(np.arange(10) % 2, -1.0, 1.0)
    y = 5.0 + signs * np.arange(1, 11) / 10  # centre 5: a result about 0 instead of the centre is wrong
    got = scale_quantile(y[:, None, None], Box([[5.0]], [[1.0]]), m)
    assert ceil(nominal_probability(m) * 10) == round(expected * 10)
    np.testing.assert_allclose(got, [expected], rtol=1e-10)


def test_box_scales_match_the_closed_form_gauge():
    """Random boxes over 7 steps with centres far from the origin and very different widths per axis and step."""
    rng = np.random.default_rng(3)
    T, d, n = 7, 3, 400
    c = rng.normal(scale=50.0, size=(T, d))
    h = np.exp(rng.normal(scale=2.0, size=(T, d)))
    y = c + h * rng.standard_t(4, size=(n, T, d))
    oracle = kth_smallest(np.max(np.abs(y - c) / h, axis=-1), P3)
    np.testing.assert_allclose(scale_quantile(y, Box(c, h), M3), oracle, rtol=1e-10)


def test_ball_scales_match_the_closed_form_gauge():
    rng = np.random.default_rng(4)
    T, d, n = 5, 2, 300
    r = np.exp(rng.normal(size=T))
    y = rng.normal(size=(n, T, d)) * r[:, None]
    origin = scale_quantile(y, Ball(np.zeros((T, d)), r), M3)
    np.testing.assert_allclose(origin, kth_smallest(np.linalg.norm(y, axis=-1) / r, P3), rtol=1e-10)
    c = rng.normal(scale=10.0, size=(T, d))  # the same rollouts about another centre: the same scales
    np.testing.assert_allclose(scale_quantile(y + c, Ball(c, r), M3), origin, rtol=1e-9)


def test_a_set_holding_every_rollout_at_half_its_size_reports_at_most_a_half():
    rng = np.random.default_rng(5)
    T, d = 6, 2
    c = rng.normal(size=(T, d))
    h = rng.uniform(0.5, 2.0, size=(T, d))
    y = c + h * rng.uniform(-0.5, 0.5, size=(1000, T, d))
    got = scale_quantile(y, Box(c, h), M3)
    assert np.all(got <= 0.5 + 1e-9), got
    assert np.all(got > 0.4), got  # and not trivially small: 0.3 % of 1000 uniform points lie beyond 0.49


def test_an_undercovering_set_reports_more_than_one():
    """A 3-sigma ball holding only the 1-sigma fraction of Gaussian rollouts (radius of the 1-sigma ball)."""
    rng = np.random.default_rng(6)
    y = rng.normal(size=(2000, 4, 2))
    r = np.full(4, np.sqrt(-2 * np.log(1 - nominal_probability(1.0))))  # chi_2 radius of the 1-sigma level
    got = scale_quantile(y, Ball(np.zeros((4, 2)), r), M3)
    assert np.all(got > 2.0), got  # sqrt(chi2_2(0.9973) / chi2_2(0.6827)) = 2.3


def test_points_on_the_centre_give_zero_and_points_off_a_flat_set_give_infinity():
    c = np.array([[1.0, 2.0]])
    assert scale_quantile(np.broadcast_to(c, (50, 1, 2)), Box(c, [[1.0, 1.0]]), M3)[0] == 0.0
    flat = Box(c, [[1.0, 0.0]])  # a segment: rollouts off its line are in no scaled copy
    y = c + np.stack([np.zeros(50), np.linspace(0.1, 1, 50)], axis=-1)[:, None, :]
    assert scale_quantile(y, flat, M3)[0] == np.inf


def _zonotopes(seed: int, T: int, d: int, g: int, gaussian: float):
    rng = np.random.default_rng(seed)
    c = rng.normal(scale=3.0, size=(T, d))
    G = rng.normal(scale=0.3, size=(T, d, g))
    A = rng.normal(size=(T, d, d))
    S = gaussian * A @ np.swapaxes(A, -1, -2) / d
    return ProbZonotope.from_parts(c, G, S), rng


@pytest.mark.parametrize("d, g, gaussian", [(2, 4, 0.05), (3, 6, 0.02), (3, 5, 0.0), (2, 0, 0.1)])
def test_probzonotope_scales_have_the_defining_property(d, g, gaussian):
    """With nothing but ``contains``: at ``s_k (1 + 1e-7)`` at least ``⌈pN⌉`` rollouts are in the scaled set, at
    ``s_k (1 − 1e-7)`` fewer (zonotopes with and without a Gaussian part, and a Gaussian alone)."""
    T, n = 5, 800
    X, rng = _zonotopes(10 * d + g, T, d, g, gaussian)
    c = X.center
    y = c + 0.4 * rng.normal(size=(n, T, d)) * (1 + np.arange(T))[:, None] / T
    s = scale_quantile(y, X, M3)
    rank = ceil(P3 * n)
    for factor, ok in ((1 + 1e-7, lambda k: k >= rank), (1 - 1e-7, lambda k: k < rank)):
        scaled = X.translate(-c).linear_map(factor * s[:, None, None] * np.eye(d)).translate(c)
        counts = scaled.contains(y, M3).sum(axis=0)
        assert all(ok(k) for k in counts), (factor, counts, rank)


@settings(max_examples=25)
@given(
    seed=st.integers(0, 2**31 - 1),
    a=st.floats(0.05, 20.0),
    d=st.sampled_from([2, 3]),
    gaussian=st.sampled_from([0.0, 0.03]),
)
def test_scaling_the_set_about_its_centre_divides_every_scale(seed, a, d, gaussian):
    """``X' = c + a (X − c)`` has gauges ``g/a``, so every ``s_k`` divides by ``a``."""
    X, rng = _zonotopes(seed, 4, d, 3 + d, gaussian)
    c = X.center
    y = c + 0.3 * rng.normal(size=(300, 4, d))
    scaled = X.translate(-c).linear_map(a * np.eye(d)).translate(c)
    base = scale_quantile(y, X, M3)
    np.testing.assert_allclose(scale_quantile(y, scaled, M3) * a, base, rtol=1e-6)


@settings(max_examples=20)
@given(seed=st.integers(0, 2**31 - 1), spread=st.floats(0.05, 0.6))
def test_a_scale_of_at_most_one_is_a_step_covered_at_the_nominal_fraction(seed, spread):
    """``s_k <= 1`` exactly where coverage counts at least ``⌈pN⌉`` rollouts (the set itself is scale 1)."""
    X, rng = _zonotopes(seed, 6, 2, 4, 0.03)
    y = X.center + spread * rng.normal(size=(400, 6, 2))
    rep = coverage(y, X, X, [0, 1], M3)
    t = tightness(y, X, X, [0, 1], M3)
    covered = rep.state_coverage * 400 >= ceil(P3 * 400)
    near = np.abs(t.state_scale - 1) < 1e-6  # on the boundary within contains' tolerance: either answer
    assert np.array_equal((t.state_scale <= 1) | near, covered | near)
    np.testing.assert_array_equal(t.state_scale, t.position_scale)


def test_angles_are_unwrapped_onto_the_centre_as_coverage_does():
    """A heading rollout 2π away from the set is the same rollout: its scale is unchanged."""
    rng = np.random.default_rng(8)
    c = np.array([[0.0, 0.0, 3.1], [1.0, 0.0, -3.1]])
    X = ProbZonotope.from_parts(c, None, np.broadcast_to(np.diag([0.01, 0.01, 0.02]), (2, 3, 3)))
    y = c + rng.normal(size=(500, 2, 3)) * [0.1, 0.1, 0.14]
    y_far = y.copy()
    y_far[..., 2] = wrap_angle(y[..., 2])  # across ±π: 2π away from the centre for about half of them
    assert np.any(np.abs(y_far - y) > 6)
    plain = tightness(y, X, X.project([0, 1]), [0, 1], M3, angle_dims=(2,))
    wrapped = tightness(y_far, X, X.project([0, 1]), [0, 1], M3, angle_dims=(2,))
    np.testing.assert_allclose(wrapped.state_scale, plain.state_scale, rtol=1e-9)
    assert np.all(plain.state_scale < 2)
    without = tightness(y_far, X, X.project([0, 1]), [0, 1], M3)  # not unwrapped: the far rollouts count as far
    assert np.all(without.state_scale > 10 * plain.state_scale)


def test_the_report_states_its_basis_and_every_step():
    rng = np.random.default_rng(9)
    c, h = rng.normal(size=(5, 2)), rng.uniform(0.5, 1.0, size=(5, 2))
    y = c + h * rng.uniform(-1.2, 1.2, size=(100, 5, 2))
    rep = tightness(y, Box(c, h), Box(c, h), [0, 1], M3)
    data = json.loads(json.dumps(to_plain(rep.as_dict()), allow_nan=False))
    assert data["rollouts"] == 100 and data["rank"] == 100 and "Monte Carlo" in data["basis"]
    oracle = kth_smallest(np.max(np.abs(y - c) / h, axis=-1), P3)
    for family in ("state", "position"):
        f = data[family]
        np.testing.assert_allclose(f["per_step"], oracle, rtol=1e-6)
        assert f["tightness_scale"] == pytest.approx(oracle.max(), rel=1e-9)
        assert f["worst_step"] == int(np.argmax(oracle))
        assert f["mean_scale"] == pytest.approx(oracle.mean(), rel=1e-9)


def test_validate_reports_tightness_consistent_with_its_coverage():
    """``safeguard validate --json``: the tightness of each family is at most 1 exactly at the steps covered at the
    nominal fraction, and the text output has the tightness line under each validation."""
    from click.testing import CliRunner

    from safeguard_core.cli import main

    runner = CliRunner()
    res = runner.invoke(main, ["validate", "--rollouts", "300", "--bias", "constant", "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    t = data["tightness"]
    assert t["rollouts"] == 300 and t["rank"] == ceil(data["nominal"] * 300)
    for family in ("state", "position"):
        scales = np.array(t[family]["per_step"])
        covered = np.array(data[f"{family}_coverage"]) * 300 >= t["rank"] - 1e-9
        near = np.abs(scales - 1) < 1e-5
        assert np.array_equal((scales <= 1) | near, covered | near)
        assert data["tightness_scale"][family] == t[family]["tightness_scale"] == pytest.approx(scales.max(), 1e-6)
        assert 0.5 < t[family]["mean_scale"] < 1.5
    text = runner.invoke(main, ["validate", "--rollouts", "300", "--bias", "constant"])
    lines = text.output.splitlines()
    assert lines[0].startswith("ok   q=1 r=1 b=1 bias=constant min_coverage=")
    assert lines[1].startswith("     tightness: state ") and "position" in lines[1] and "300 rollouts" in lines[1]


def test_compare_tells_two_sound_set_types_apart_by_tightness(tmp_path):
    """``compare`` of the probabilistic zonotope against the bounded zonotope: both sound, the zonotope's sets far
    larger, so its tightness scales are far smaller (a number in the table and in compare.json)."""
    from safeguard_core.experiments.compare import run_compare

    variants = ["set_type.plugin=probzonotope", "set_type.plugin=zonotope"]
    data = run_compare(
        None, variants, str(tmp_path / "c"), rollouts=40, envs=1, campaign_rollouts=1, workers=1, candidates=0
    )
    saved = json.loads((tmp_path / "c" / "compare.json").read_text())
    scales = [
        [v["coverage"][model]["tightness"]["position"]["tightness_scale"] for model in v["coverage"]]
        for v in saved["variants"]
    ]
    assert all(0.3 < s < 1.5 for s in scales[0]), scales
    assert all(s < 0.7 * p for s, p in zip(scales[1], scales[0])), scales
    for v in data["variants"]:
        for model, cov in v["coverage"].items():
            assert len(cov["tightness"]["state"]["per_step"]) == len(cov["tightness"]["position"]["per_step"])
    md = (tmp_path / "c" / "compare.md").read_text()
    rows = [line for line in md.splitlines() if line.startswith("| tightness scale, bias `constant`")]
    assert len(rows) == 1
    cells = [cell.strip() for cell in rows[0].split("|")[2:-1]]
    assert len(cells) == 2 and cells[0] != cells[1]
    assert float(cells[0].split()[0]) == pytest.approx(scales[0][0], rel=1e-3)
    assert "Tightness: per step the smallest scale" in md


def test_points_of_the_wrong_shape_are_one_input_error():
    from safeguard_core.contract.errors import InputError

    with pytest.raises(InputError, match=r"expected points of shape \(N, T, 2\), got shape \(10, 2\)"):
        scale_quantile(np.zeros((10, 2)), Box(np.zeros((1, 2)), np.ones((1, 2))), M3)
