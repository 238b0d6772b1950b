"""Bounded ellipsoids downstream (issue #26 item 2): the pictures' support points, ``reach --json``, plan.json's
certificate and ``safeguard verify`` read ``confidence_shapes`` — every bounded ellipsoid ``Ell(F_j)`` beside the
zonotope and the Gaussian part, labelled bounded vs Gaussian — not the folded outer ellipsoid of ``confidence_parts``.

Oracles: the support function of a Minkowski sum is the sum of the parts' supports (``|Gᵀl|₁``, ``|F_jᵀl|₂``,
``|Eᵀl|₂``), written out here from the raw parts; set membership of a point is tested against that support in many
directions (a convex set is the intersection of its supporting half-spaces)."""

from __future__ import annotations

import copy
import json
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from scipy import stats

from safeguard_core import Session
from safeguard_core.analysis.certificate import CERTIFICATE_FORMAT, Certificate, SetSpan, certificate_json
from safeguard_core.analysis.coverage import tail_probability
from safeguard_core.contract.errors import InputError
from safeguard_core.contract.kinds import ConfidenceShapes
from safeguard_core.experiments.reach_report import analysis_stack, reach_json, reach_text
from safeguard_core.output.plotting import support_points
from safeguard_core.planning.verify import PlanFile, read_plan_file, verify_plan
from safeguard_core.scenarios.files import resolve_scenario
from tests.test_ellipsoid_sums import EllipsoidSum

M = 3.0


def _h(c, G, F, E, l):
    """Exact support of ``c ⊕ Z(0, G) ⊕ Ell(F_1) ⊕ … ⊕ Ell(E)`` (one set: ``c (d,)``, ``F (k, d, d)``) in the
    directions ``l (D, d)``: the sum of the parts' supports."""
    return (
        l @ c + np.abs(l @ G).sum(-1) + sum(np.linalg.norm(l @ f, axis=-1) for f in F) + np.linalg.norm(l @ E, axis=-1)
    )


def _unit(rng, n, d):
    v = rng.normal(size=(n, d))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _random_set(rng, T, d, k):
    c = rng.normal(size=(T, d))
    G = rng.normal(size=(T, d, 2)) * 0.2
    F = rng.normal(size=(T, k, d, d)) * rng.uniform(0.1, 0.8, size=(T, k, 1, 1))
    F[:, 0, :, -1] = 0.0  # a flat ellipsoid: Fᵀl = 0 in some directions
    E = rng.normal(size=(T, d, d)) * 0.3
    return c, G, F, E


def _boundary_gaps(points, c, G, F, E, dirs, probes):
    """``(support gap, outside)`` per set: how far ``dᵀx`` falls short of the exact support in the point's own
    direction (0: on the supporting hyperplane), and how far the point lies beyond the exact support in any of the
    ``probes`` directions (<= 0: inside the set)."""
    gap, out = [], []
    for t in range(c.shape[0]):
        x = points[t]  # (D, d)
        gap.append(np.max(np.abs(_h(c[t], G[t], F[t], E[t], dirs) - np.einsum("Dd,Dd->D", dirs, x))))
        out.append(np.max(x @ probes.T - _h(c[t], G[t], F[t], E[t], probes)[None, :]))
    return np.array(gap), np.array(out)


# -- support_points ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("d", [2, 3])
def test_support_points_lie_on_the_boundary_of_the_exact_sum(d):
    rng = np.random.default_rng(d)
    c, G, F, E = _random_set(rng, 6, d, 3)
    sets = EllipsoidSum(c, G, F, E)
    dirs = _unit(rng, 64, d)
    pts = support_points(sets, M, dirs)  # (T, D, d)
    assert pts.shape == (6, 64, d)
    gap, out = _boundary_gaps(pts, c, G, F, E, dirs, _unit(rng, 2000, d))
    scale = 1.0 + np.max(np.abs(pts))
    assert np.all(gap <= 1e-12 * scale), gap
    assert np.all(out <= 1e-12 * scale), out


def test_support_points_of_a_direction_a_flat_ellipsoid_does_not_see():
    """``Fᵀl = 0`` (a flat ellipsoid seen edge-on): its support point is 0, not NaN."""
    F = np.zeros((1, 1, 2, 2))
    F[0, 0, 0, 0] = 1.0  # the segment [-1, 1] × {0}
    sets = EllipsoidSum(np.zeros((1, 2)), np.zeros((1, 2, 0)), F, np.zeros((1, 2, 2)))
    pts = support_points(sets, M, np.array([[0.0, 1.0], [1.0, 0.0]]))
    np.testing.assert_array_equal(pts[0], [[0.0, 0.0], [1.0, 0.0]])


def test_support_points_that_drop_an_ellipsoid_are_caught():
    """The check above can fail: support points of the sum without its last bounded ellipsoid (the planted bug)
    fall short of the exact support."""
    rng = np.random.default_rng(5)
    c, G, F, E = _random_set(rng, 4, 2, 2)
    dirs = _unit(rng, 32, 2)
    dropped = support_points(EllipsoidSum(c, G, F[:, :-1], E), M, dirs)
    gap, _ = _boundary_gaps(dropped, c, G, F, E, dirs, dirs)
    assert np.all(gap > 1e-3)


# -- reach --json --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rover_analysis():
    return analysis_stack("rover")


def test_reach_json_labels_bounded_ellipsoids_and_the_gaussian_covariance(rover_analysis, monkeypatch):
    """A stub analysis whose position sets have two bounded ellipsoids (one of them zero at step 1): the JSON lists
    the nonzero ellipsoids per step, labels them bounded, and its covariance is the Gaussian part alone
    (``E Eᵀ / r²``), not the folded outer ellipsoid."""
    import safeguard_core.analysis.reach as reach_module
    from safeguard_core.contract.references import make_references

    stack = rover_analysis
    params = np.asarray(stack.scenario.simulation["reference_params"], dtype=float)
    T1 = make_references(stack.dynamics, stack.scenario.world.start, params).n_steps + 1
    rng = np.random.default_rng(2)
    c, G, F, E = _random_set(rng, T1, 2, 2)
    G[:, :, 1] = 0.0  # a zero generator: dropped, as before
    F[1, 0] = 0.0  # a zero ellipsoid: dropped too
    monkeypatch.setattr(
        reach_module, "reach_with_stack", lambda *a, **k: SimpleNamespace(position=EllipsoidSum(c, G, F, E))
    )
    data = json.loads(json.dumps(reach_json(stack, params)))
    assert data["parts"] == {"bounded": ["generators", "ellipsoids"], "gaussian": ["covariance"]}
    steps = data["steps"]
    assert len(steps) == T1
    r = float(np.sqrt(stats.chi2.isf(tail_probability(stack.scenario.m), 2)))
    for s in steps:
        k = s["k"]
        want = [F[k, j] for j in range(2) if not (k == 1 and j == 0)]
        assert len(s["ellipsoids"]) == len(want)
        np.testing.assert_array_equal(np.array(s["ellipsoids"]), np.array(want))
        np.testing.assert_allclose(np.array(s["covariance"]), E[k] @ E[k].T / r**2, rtol=1e-13, atol=0)
        assert s["radius"] == r
        np.testing.assert_array_equal(np.array(s["generators"]), G[k][:, :1])
        # the set the JSON describes is the exact one: its support from the JSON's parts alone
        l = _unit(rng, 16, 2)
        cov = np.array(s["covariance"])
        h = (
            l @ np.array(s["center"])
            + np.abs(l @ np.array(s["generators"])).sum(-1)
            + sum(np.linalg.norm(l @ np.array(f), axis=-1) for f in s["ellipsoids"])
            + s["radius"] * np.sqrt(np.einsum("Di,ij,Dj->D", l, cov, l))
        )
        np.testing.assert_allclose(h, _h(c[k], G[k], F[k], E[k], l), rtol=1e-12)
    lines = reach_text(data)
    assert lines[0].split() == ["k", "x_ref", "y_ref", "gens", "ells", "sd_x", "sd_y"]
    assert [int(line.split()[4]) for line in lines[1:3]] == [2, 1]


def test_reach_json_of_a_probzonotope_has_no_ellipsoids(rover_analysis):
    stack = rover_analysis
    data = reach_json(stack, np.asarray(stack.scenario.simulation["reference_params"], dtype=float))
    assert all(s["ellipsoids"] == [] for s in data["steps"])
    assert "ells" not in reach_text(data)[0].split()  # the table is unchanged without bounded ellipsoids


# -- the certificate -----------------------------------------------------------------------------------------------
def _certificate(spans, n):
    return Certificate(
        m=M,
        linearization="zonotope",
        claim="sound",
        claim_reason="",
        P0=np.eye(4),
        spans=tuple(spans),
        levels=np.full(n, M),
        segment_of_step=np.zeros(n, dtype=int),
        tail_start=n - 1,
        fingerprint="sha256:0",
        fingerprint_data={},
    )


def test_certificate_json_pads_bounded_ellipsoids_and_keeps_the_exact_gaussian_part():
    """Two spans, one with one bounded ellipsoid and one with two: plan.json's position_sets hold both, zero-padded
    to two per step, labelled bounded; ``ellipsoid`` is the Gaussian part exactly (not the folded outer one)."""
    rng = np.random.default_rng(3)
    a, b = _random_set(rng, 4, 2, 1), _random_set(rng, 3, 2, 2)
    spans = [SetSpan(EllipsoidSum(*a), np.array([0, 1, 2]), 0), SetSpan(EllipsoidSum(*b), np.array([0, 1, 2]), 3)]
    cert = _certificate(spans, 6)
    c, G, F, E = cert.position_parts()
    assert F.shape == (6, 2, 2, 2) and G.shape == (6, 2, 2)
    np.testing.assert_array_equal(F[:3, :1], a[2][:3])
    np.testing.assert_array_equal(F[:3, 1], 0.0)
    np.testing.assert_array_equal(F[3:], b[2])
    np.testing.assert_array_equal(E, np.concatenate([a[3][:3], b[3]]))
    data = json.loads(json.dumps(certificate_json(cert)))
    assert data["format"] == CERTIFICATE_FORMAT == 3
    ps = data["position_sets"]
    assert ps["parts"] == {"bounded": ["generators", "bounded_ellipsoids"], "gaussian": ["ellipsoid"]}
    assert "sum_j F_j u_j" in ps["form"] and "confidence_shapes" in ps["form"]
    np.testing.assert_array_equal(np.array(ps["bounded_ellipsoids"]), F)
    np.testing.assert_array_equal(np.array(ps["ellipsoid"]), E)
    np.testing.assert_array_equal(np.array(ps["center"]), np.concatenate([a[0][:3], b[0]]))


def test_certificate_broadcasts_a_shared_ellipsoid():
    """A type whose bounded ellipsoid is shared by every step (batch dims broadcast) gets one copy per step."""
    rng = np.random.default_rng(4)
    c, G, F, E = _random_set(rng, 3, 2, 1)

    class Shared(EllipsoidSum):
        def confidence_shapes(self, m):
            return ConfidenceShapes(self.c, self.G, self.F[0], self.E)  # F (1, d, d): no batch dim

    cert = _certificate([SetSpan(Shared(c, G, F, E), np.array([0, 2]), 0)], 2)
    _, _, Fc, _ = cert.position_parts()
    np.testing.assert_array_equal(Fc, np.stack([F[0], F[0]]))


# -- safeguard verify ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ellipsoid_plan():
    """A rover plan whose probabilistic zonotopes also report two bounded ellipsoids (functions of their own
    Gaussian part, so a rebuild gives them again), with the stack that made it."""
    from safeguard_reference.sets import ProbZonotope

    from safeguard_core.planning.safeguard import Safeguard

    def shapes(self, m):
        c, G, E = self.confidence_parts(m)
        rot = np.array([[0.0, -1.0], [1.0, 0.0]])
        return ConfidenceShapes(c, G, np.stack([0.1 * E, 0.05 * E @ rot], axis=-3), E)

    mp = pytest.MonkeyPatch()
    mp.setattr(ProbZonotope, "confidence_shapes", shapes)
    session = Session()
    stack = resolve_scenario("rover", (), session).build(session)
    stack = replace(stack, scenario=replace(stack.scenario, max_segments=3))
    plan = Safeguard(stack).plan(np.random.default_rng(0))
    cert = json.loads(json.dumps(certificate_json(plan.certificate)))
    ref = plan.reference
    pf = PlanFile(
        stack.scenario.world, np.array(ref.x), np.array(ref.u), np.array(plan.gains), ref.dt, ref.segment_end, cert
    )
    yield stack, pf
    mp.undo()


def test_verify_accepts_an_untouched_certificate_with_bounded_ellipsoids(ellipsoid_plan):
    stack, pf = ellipsoid_plan
    F = np.array(pf.cert["position_sets"]["bounded_ellipsoids"])
    assert F.shape[1] == 2 and np.all(np.abs(F).max(axis=(1, 2, 3)) > 0)
    assert verify_plan(stack, pf) == []


def _edited(pf, edit):
    cert = copy.deepcopy(pf.cert)
    edit(cert["position_sets"])
    return replace(pf, cert=cert)


def test_verify_fails_edited_bounded_ellipsoids(ellipsoid_plan):
    stack, pf = ellipsoid_plan

    def scale(ps):
        ps["bounded_ellipsoids"] = (np.array(ps["bounded_ellipsoids"]) * 1.1).tolist()

    fails = verify_plan(stack, _edited(pf, scale))
    assert len(fails) == 1 and fails[0].startswith("sets: the rebuilt level-3 position sets differ"), fails


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda ps: ps.pop("bounded_ellipsoids"), "certificate: position_sets has no bounded_ellipsoids"),
        (lambda ps: ps.update(bounded_ellipsoids=[[1.0, 2.0]]), "certificate: expected bounded ellipsoids of shape"),
        (lambda ps: ps.update(bounded_ellipsoids="big"), "certificate: P0, levels and position_sets (center, "),
        (
            lambda ps: ps.update(bounded_ellipsoids=(np.array(ps["bounded_ellipsoids"]) + np.inf).tolist()),
            "sets: the certificate's position sets are not finite",
        ),
    ],
    ids=["missing", "shape", "not-numbers", "infinite"],
)
def test_verify_bad_bounded_ellipsoids_are_one_fail_line(ellipsoid_plan, edit, message):
    stack, pf = ellipsoid_plan
    fails = verify_plan(stack, _edited(pf, edit))
    assert len(fails) == 1 and fails[0].startswith(message), fails


def test_an_old_format_certificate_is_one_clear_line(tmp_path):
    p = tmp_path / "plan.json"
    p.write_text(json.dumps({"plans": {"safeguarded": {"certificate": {"format": 1}}}}))
    with pytest.raises(InputError) as info:
        read_plan_file(p)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.endswith(
        f"plans.safeguarded.certificate: expected format {CERTIFICATE_FORMAT}, got 1 (written by an older version: "
        "re-plan with `safeguard run`)"
    )
