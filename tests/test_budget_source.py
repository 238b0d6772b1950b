"""An over-large sampling budget from ``[safeguard] max_candidates`` is reported as the scenario's, before any work,
by every command that takes it (``--candidates`` only when it was given)."""

from __future__ import annotations

import pytest

from safeguard_core.cli import run

HUGE = "safeguard.max_candidates=100000000"


@pytest.mark.parametrize(
    "argv",
    [
        ["run"],
        ["campaign", "--factors", "1", "--envs", "1", "--rollouts", "1", "--workers", "1", "--no-progress"],
    ],
)
def test_a_budget_from_the_scenario_is_named_as_the_scenarios(argv, tmp_path, capsys):
    assert run(argv + ["--out", str(tmp_path / "o"), "--set", HUGE]) != 0
    err = capsys.readouterr().err.strip()
    assert "[safeguard] max_candidates: expected an integer in [0, 100000], got 100000000" in err, err
    assert "--candidates" not in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_the_option_is_still_named_when_given(tmp_path, capsys):
    assert run(["run", "--out", str(tmp_path / "o"), "--candidates", "100000000"]) != 0
    assert "--candidates: expected an integer in [0, 100000], got 100000000" in capsys.readouterr().err


def test_compare_checks_every_variants_budget_before_any_work(tmp_path, capsys, monkeypatch):
    """The second variant's budget is too large: compare must say so before the first variant's validation and
    campaign run (on a real compare minutes of work, then thrown away)."""
    from safeguard_core.experiments import campaign
    from safeguard_core.simulation import validate

    def no_work(*args, **kwargs):
        raise AssertionError("work started before every variant was checked")

    monkeypatch.setattr(campaign, "run_campaign", no_work)
    monkeypatch.setattr(validate, "validate_scenario", no_work)
    out = tmp_path / "c"
    assert (
        run(
            [
                "compare",
                "--variant",
                "scenario.m=3",
                "--variant",
                HUGE,
                "--rollouts",
                "100",
                "--envs",
                "1",
                "--campaign-rollouts",
                "1",
                "--workers",
                "1",
                "--out",
                str(out),
            ]
        )
        != 0
    )
    err = capsys.readouterr().err.strip()
    assert "[safeguard] max_candidates: expected an integer in [0, 100000], got 100000000" in err, err
    assert not out.exists()
