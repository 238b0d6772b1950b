"""``safeguard_core.testing.soundness.check_plan_soundness``: a sound plan passes (its report returned), a rejected
report is one ``AssertionError`` naming the worst step, its coverage, the nominal and the p-value."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from safeguard_core import Session, load_scenario
from safeguard_core.scenarios.scenario import ANALYSIS_KINDS
from safeguard_core.testing import soundness


def test_check_plan_soundness_passes_a_sound_plan_and_raises_on_a_rejected_report(monkeypatch):
    s = load_scenario().build(Session(), ANALYSIS_KINDS)
    args = (s.dynamics, s.sensor, s.estimator, s.controller, s.set_type, s.scenario.m, s.estimator.P0)
    x0, params = np.array([-5.0, 0.0, 0.0, 0.0]), np.array([[0.2, 0.5], [-0.1, 0.4]])
    rep = soundness.check_plan_soundness(*args, x0, params, n_rollouts=2000, seed=3)
    assert rep.passed and rep.rollouts == 2000 and len(rep.end_generators) == 2
    bad = dataclasses.replace(rep, passed=False, worst_step=7, min_coverage=0.9, min_p_value=1e-9)
    monkeypatch.setattr(soundness, "plan_coverage", lambda *a, **k: bad)
    with pytest.raises(
        AssertionError, match=r"step 7 covers 0\.9000 < nominal 0\.99.*\(p-value 1\.00e-09, .*2000 rollouts\)"
    ):
        soundness.check_plan_soundness(*args, x0, params)
