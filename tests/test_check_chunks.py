"""The safety check in chunks: same answers as one call, bounded memory for any batch; ``safeguard bench check``."""

from __future__ import annotations

import json
import math
import tracemalloc

import numpy as np
import pytest

from safeguard_core import Session, load_scenario
from safeguard_core.analysis.reach import initial_start
from safeguard_core.cli import run
from safeguard_core.planning import safeguard as sg_module
from safeguard_core.planning.safeguard import Safeguard


@pytest.fixture(scope="module")
def guard():
    stack = load_scenario().build(Session())
    g = Safeguard(stack)
    g.warm_up()
    return g, stack


def _params(stack, n, seed=0):
    """``n`` parameter vectors uniform in the dynamics' limits."""
    dyn = stack.dynamics
    return np.random.default_rng(seed).uniform(dyn.param_low, dyn.param_high, size=(n, dyn.n_params))


def test_chunks_give_the_same_answers_as_one_call(guard, monkeypatch):
    g, stack = guard
    dyn = stack.dynamics
    x0 = np.array([-3.6, 0.4, 0.0, 0.0])  # 1.3 m before the first box's face: many candidates reach it
    start = initial_start(stack.set_type, g.P0, stack.scenario.m, dyn.n_x)
    params = _params(stack, 700)
    _, whole = g._candidates(x0, params, start, 0)
    assert 0.1 < whole.mean() < 0.9, whole.mean()  # both answers occur
    monkeypatch.setattr(sg_module, "CHECK_CHUNK", 64)  # 11 chunks, the last one partial
    _, chunked = g._candidates(x0, params, start, 0)
    np.testing.assert_array_equal(chunked, whole)


def test_memory_stays_bounded_for_a_large_batch(guard, monkeypatch):
    """Traced peak of one check of 6,000 candidates in chunks of 500 is far below the unchunked call's (about 50 KB
    per candidate, measured: 100,000 candidates at once peaked at 5.3 GB before chunking)."""
    g, stack = guard
    dyn = stack.dynamics
    x0 = np.asarray(stack.scenario.world.start, float)
    start = initial_start(stack.set_type, g.P0, stack.scenario.m, dyn.n_x)

    def peak(n: int, chunk: int) -> float:
        monkeypatch.setattr(sg_module, "CHECK_CHUNK", chunk)
        params = _params(stack, n, seed=1)
        tracemalloc.start()
        try:
            g._candidates(x0, params, start, 0)
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    unchunked = peak(6000, 10**9)
    chunked = peak(6000, 500)
    assert chunked < 0.3 * unchunked, (chunked, unchunked)
    assert unchunked / 6000 > 20 * 1024  # the unchunked analysis does hold tens of KB per candidate


def test_bench_check_json(capsys):
    assert run(["bench", "check", "--json", "--repeats", "1", "--batch", "40", "--memory", "300"]) == 0
    data = json.loads(capsys.readouterr().out)
    per = data["check_us_per_candidate"] * 1e-6
    assert per > 0 and data["single_check_ms"] > 0
    assert data["candidates_per_segment_budget"] == math.floor(data["segment_duration_s"] / per)
    assert data["segment_duration_s"] == pytest.approx(15 * 0.2)
    assert data["batch"] == 40 and data["memory_candidates"] == 300 and data["memory_peak_mb"] > 0
    assert data["memory_kb_per_candidate"] == pytest.approx(data["memory_peak_mb"] * 1024 / 300)
    assert data["chunk"] == sg_module.CHECK_CHUNK


def test_a_multi_dimensional_batch_is_chunked_too(guard, monkeypatch):
    """``check``'s promise is bounded memory for any batch: a (3, 20) batch over a chunk of 8 is checked in calls of
    at most 8 candidates, with the same answers in the batch's shape."""
    g, stack = guard
    dyn = stack.dynamics
    x0 = np.array([-3.6, 0.4, 0.0, 0.0])
    start = initial_start(stack.set_type, g.P0, stack.scenario.m, dyn.n_x)
    params = _params(stack, 60, seed=2).reshape(3, 20, dyn.n_params)
    refs, whole = g._candidates(x0, params, start, 0)
    assert whole.shape == (3, 20) and 0 < whole.mean() < 1
    sizes = []
    inner = g._check

    def spy(r, s, t, *rest):
        sizes.append(r.batch_shape)
        return inner(r, s, t, *rest)

    monkeypatch.setattr(sg_module, "CHECK_CHUNK", 8)
    monkeypatch.setattr(g, "_check", spy)
    chunked = g.check(refs, start, 0)
    assert sizes and all(len(b) == 1 and b[0] <= 8 for b in sizes), sizes
    np.testing.assert_array_equal(chunked, whole)
