"""``contains`` of the 2-D obstacles (``safeguard_core.contract.world``) against independent formulas: a rotated square
is a box in its own frame (distance ``|max(|p'| − h, 0)|``), a disk a distance to its centre."""

from __future__ import annotations

import numpy as np

from safeguard_core.contract.world import Box, Disk, Moving, Polygon


def _square(angle, half=0.5, center=(0.3, -0.2)):
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * half
    return Polygon(corners[::-1] @ R.T + center), R, np.asarray(center)  # clockwise on purpose: the hull reorders


def test_polygon_contains_with_and_without_footprint_is_the_box_distance_in_its_frame():
    rng = np.random.default_rng(0)
    poly, R, c = _square(0.4)
    p = rng.uniform(-1.5, 1.5, size=(2000, 2))
    local = (p - c) @ R  # coordinates in the square's frame
    dist = np.linalg.norm(np.maximum(np.abs(local) - 0.5, 0.0), axis=-1)
    inside = np.all(np.abs(local) <= 0.5, axis=-1)
    away = np.abs(np.abs(local) - 0.5).min(-1) > 1e-9
    np.testing.assert_array_equal(poly.contains(p)[away], inside[away])
    clear = np.abs(dist - 0.2) > 1e-9
    np.testing.assert_array_equal(poly.contains(p, 0.2)[clear], (dist <= 0.2)[clear])
    assert 0.05 < inside.mean() < 0.5 and (dist <= 0.2).mean() > inside.mean()
    assert poly.contains(p.reshape(40, 50, 2), 0.2).shape == (40, 50)


def test_disk_and_moving_contains():
    rng = np.random.default_rng(1)
    p = rng.uniform(-2, 2, size=(500, 2))
    disk = Disk([0.5, 0.1], 0.7)
    r = np.linalg.norm(p - [0.5, 0.1], axis=-1)
    np.testing.assert_array_equal(disk.contains(p), r <= 0.7)
    np.testing.assert_array_equal(disk.contains(p, 0.25), r <= 0.95)
    mv = Moving(lambda k: Disk([0.5 * k, 0.0], 0.4) if k % 2 else Box([0.5 * k, 0.0], [0.4, 0.4]))
    for k in (2, 3):
        want = np.linalg.norm(p - [0.5 * k, 0], axis=-1) <= 0.5 if k % 2 else np.all(np.abs(p - [1.0, 0]) <= 0.4, -1)
        clear = np.abs(np.linalg.norm(p - [0.5 * k, 0], axis=-1) - 0.5) > 1e-9
        got = mv.contains(p, 0.1 if k % 2 else 0.0, k=k)
        np.testing.assert_array_equal(got[clear], want[clear])
    np.testing.assert_array_equal(mv.contains(p), mv.at(0).contains(p))  # k defaults to 0
