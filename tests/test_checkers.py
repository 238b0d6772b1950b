"""Collision checkers: the conformance suite for every registered checker, plus unit tests."""
import numpy as np
import pytest

from safeguard_core.errors import InputError
from safeguard_core.obstacles import Box, Disk, Moving, Polygon
from safeguard_core.registry import Session
from safeguard_core.testing import check_checker_brute_force, checker_oracle_counts, collision_checker_checks
from safeguard_core.testing.sets import level_radius

SESSION = Session()
CHECKERS = sorted(SESSION.components["collision_checker"])
REFERENCE = SESSION.build("collision_checker", "exact")
PZ = SESSION.build("set_type", "probzonotope")


# Batched brute force (safeguard_core.testing.check_checker_brute_force): the exact checker gets the kit's
# default sizes (24,000 2-D sets, 6,000 3-D; about 4 s + 1.5 s single-core); fcl makes one python-fcl call per
# set and obstacle, so it gets 2,000 2-D sets (about 1.5 s) and 200 3-D sets (about 2 s).
SIZES = {"fcl": {"examples": 12, "n_sets": 2000, "n_sets_3d": 200}}
DEFAULT_SIZES = {"examples": 40}


def _cases():
    out = []
    for name in CHECKERS:
        chk = SESSION.build("collision_checker", name)
        ref = REFERENCE if name != "exact" else None
        for cname, fn in collision_checker_checks(chk, ref, set_type=PZ, **SIZES.get(name, DEFAULT_SIZES)):
            out.append((name, cname, fn))
    return out


CASES = _cases()


@pytest.mark.parametrize("checker_name, check_name, check", CASES, ids=[f"{a}-{b}" for a, b, _ in CASES])
def test_conformance(checker_name, check_name, check):
    check()


def test_reference_checkers_registered():
    assert {"exact", "fcl"} <= set(CHECKERS)


def test_exact_known_distances():
    """A unit-covariance set at distance D from a box edge: disjoint iff D > r (3.4394) + footprint."""
    box = Box([0.0, 0.0], [1.0, 1.0])
    D = np.array([3.43, 3.45, 3.5, 3.6, 5.0])
    c = np.stack([1.0 + D, np.zeros_like(D)], -1)[None]  # (1, 5, 2)
    s = PZ.wrap(c, None, np.eye(2))
    got = REFERENCE.disjoint(s, [box], 3.0)
    np.testing.assert_array_equal(got[0], D > 3.4394)
    got = REFERENCE.disjoint(s, [box], 3.0, footprint=0.1)
    np.testing.assert_array_equal(got[0], D > 3.5394)
    # a zonotope generator along x adds its length
    s2 = PZ.wrap(c, np.array([[0.2], [0.0]]), np.eye(2))
    np.testing.assert_array_equal(REFERENCE.disjoint(s2, [box], 3.0)[0], D > 3.6394)
    # corner: diagonal distance counts, not the coordinate distance
    cc = np.array([[[1 + 2.5, 1 + 2.5]]])
    assert REFERENCE.disjoint(PZ.wrap(cc, None, np.eye(2)), [box], 3.0)[0, 0]  # |(2.5,2.5)| = 3.54 > 3.44


def test_exact_disk_and_polygon():
    disk = Disk([0.0, 0.0], 1.0)
    c = np.array([[[1.5, 0.0], [1.4, 0.0]]])  # segment [1.05, 1.95] misses, [0.95, 1.85] hits
    s = PZ.wrap(c, np.array([[0.5], [0.0]]) * 0.9, np.zeros((2, 2)))  # pure zonotope: segment of half 0.45
    np.testing.assert_array_equal(REFERENCE.disjoint(s, [disk], 3.0)[0], [True, False])
    tri = Polygon([[0, 0], [2, 0], [0, 2]])
    p = np.array([[[1.2, 1.2], [1.02, 1.02]]])  # hypotenuse x + y = 2: distances 0.283 and 0.028
    s = PZ.wrap(p, None, np.eye(2) * (0.05 / 3.4394) ** 2)  # ellipse radius 0.05
    np.testing.assert_array_equal(REFERENCE.disjoint(s, [tri], 3.0)[0], [True, False])


def test_singular_covariance_and_point_sets():
    box = Box([0.0, 0.0], [1.0, 1.0])
    c = np.array([[[1.0 + 1e-6, 0.0], [1.0 - 1e-9, 0.0], [3.0, 0.0]]])
    s = PZ.wrap(c)
    np.testing.assert_array_equal(REFERENCE.disjoint(s, [box], 3.0)[0], [True, False, True])
    flat = PZ.wrap(np.array([[[2.0, 0.0]]]), None, np.diag([0.09, 0.0]))  # flat ellipse, half length 3.44*0.3
    assert not REFERENCE.disjoint(flat, [box], 3.0)[0, 0]
    flat_y = PZ.wrap(np.array([[[2.0, 0.0]]]), None, np.diag([0.0, 0.09]))
    assert REFERENCE.disjoint(flat_y, [box], 3.0)[0, 0]


def test_moving_and_time_indices():
    mv = Moving(lambda k: Box([float(k), 0.0], [0.2, 0.2]))
    c = np.zeros((3, 4, 2))
    c[..., 0] = np.arange(4)
    s = PZ.wrap(c, None, np.eye(2) * 1e-4)
    assert not REFERENCE.disjoint(s, [mv], 3.0).any()  # obstacle sits on every step
    assert REFERENCE.disjoint(s, [mv], 3.0, time_indices=np.arange(4) + 2).all()


def test_bad_inputs():
    s = PZ.wrap(np.zeros((2, 3, 2)))
    with pytest.raises(InputError, match="time_indices"):
        REFERENCE.disjoint(s, [Box([0, 0], [1, 1])], 3.0, time_indices=[0, 1])
    with pytest.raises(InputError, match="3-D obstacle"):
        REFERENCE.disjoint(PZ.wrap(np.zeros((1, 3))), [Box([0, 0], [1, 1])], 3.0)
    with pytest.raises(InputError, match="footprint"):
        REFERENCE.disjoint(s, [Box([0, 0], [1, 1])], 3.0, footprint=float("nan"))


class _ShrunkEllipse:
    """A subtly unsound checker: the exact checker on the set with its ellipse shrunk by ``k`` (radius)."""

    exact = True

    def __init__(self, k):
        self.k = k

    def disjoint(self, sets, obstacles, m, time_indices=None, footprint=0.0):
        c, G, E = sets.confidence_parts(m)
        S = (self.k / level_radius(m, c.shape[-1])) ** 2 * E @ np.swapaxes(E, -1, -2)
        return REFERENCE.disjoint(PZ.wrap(c, G, S), obstacles, m, time_indices=time_indices, footprint=footprint)


def test_brute_force_oracle_decides_almost_every_case_and_catches_a_one_percent_shrink():
    """The kit's batched oracle is not vacuous: on 6,000 random near-touching sets it proves a collision or a
    separation for all but ~1 % (the near-touching rest), and it catches an ellipse shrunk by 1 %
    (12 false "disjoint" with seed 0). About 3 s single-core."""
    counts = checker_oracle_counts(REFERENCE, PZ, 6000, seed=1)
    assert counts.false_disjoint == 0 and counts.missed_separation == 0, counts.examples
    assert counts.surely_hit > 0.3 * counts.sets and counts.surely_free > 0.5 * counts.sets
    assert counts.surely_hit + counts.surely_free > 0.99 * counts.sets
    with pytest.raises(AssertionError, match="false 'disjoint'"):
        check_checker_brute_force(_ShrunkEllipse(0.99), PZ, 6000, seed=0)


@pytest.mark.parametrize("answer", ["floats", "list", "row"])
def test_the_kit_catches_answers_the_safeguard_would_refuse(answer):
    """``check_checker_answer_type`` fails for the answers that ``safety.checked_answer`` treats as faults,
    and passes for the reference checker (the same kit, so a plugin author finds out before a robot does)."""
    from safeguard_core import Session
    from safeguard_core.testing.sets import check_checker_answer_type

    exact = Session().build("collision_checker", "exact", {})
    check_checker_answer_type(exact)

    class Bad:
        def disjoint(self, sets, obstacles, m, time_indices=None, footprint=0.0):
            free = exact.disjoint(sets, obstacles, m, time_indices=time_indices, footprint=footprint)
            return {"floats": free.astype(float), "list": free.tolist(), "row": free.reshape(-1, free.shape[-1])[0]}[answer]

    with pytest.raises(AssertionError, match="expected a boolean array"):
        check_checker_answer_type(Bad())
