"""``safeguard campaign-table``: finished campaigns side by side, paired by scenario; mismatched ones refused."""

from __future__ import annotations

import json
import os

import pytest
from click.testing import CliRunner

from safeguard_core.cli import main
from safeguard_core.contract.errors import InputError
from safeguard_core.experiments.campaign import campaigns_markdown, read_campaign


def planner(goal, failsafe=0.0, risk=0.01, collisions=0):
    return {
        "goal_fraction": goal,
        "failsafe_fraction": failsafe,
        "safe_fraction": 1.0,
        "path_length": 12.5,
        "candidates_per_segment": 10.0,
        "planning_time_per_segment_s": 0.004,
        "risk_bound": risk,
        "collisions": collisions,
        "rollouts": 100,
    }


def campaign(goals, sampler="random", **over):
    scenarios = [
        {
            "index": i,
            "q": q,
            "r": 1.0,
            "b": 1.0,
            "total": q + 2.0,
            "direct": planner(0.95),
            "safeguarded": planner(g, risk=0.02 * (i + 1)),
        }
        for i, (q, g) in enumerate(goals)
    ]
    data = {
        "envs": 2,
        "rollouts": 50,
        "seed": 0,
        "factors": [1.0, 2.0],
        "bias_model": "constant",
        "m": 3.0,
        "baseline_fingerprint": "rover0123456789a",
        "safeguard": {"sampler": sampler},
        "scenarios": scenarios,
    }
    data.update(over)
    return data


def test_rows_pair_scenarios_in_order_of_total_uncertainty_and_count_shortfalls():
    a = campaign([(2.0, 0.90), (1.0, 0.99)])  # listed out of order: the table sorts by total
    b = campaign([(2.0, 0.97), (1.0, 0.96)], sampler="cem")
    text = campaigns_markdown(["random", "cem"], [a, b])
    lines = text.splitlines()
    first, second, total = lines[2].split(" | "), lines[3].split(" | "), lines[4].split(" | ")
    assert first[0] == "| 1" and first[4] == "99.00%" and first[11] == "96.00%"
    assert second[0] == "| 2" and second[4] == "90.00%" and second[11] == "97.00%"
    assert total[4] == "94.50%" and total[11] == "96.50%"  # means over the scenarios
    assert first[9] == "4"  # ms per segment, from seconds
    assert "below the planner alone's in 1 of 2 scenarios: (2, 1, 1)" in text  # random: 0.90 < 0.95
    assert "`cem` (sampler `cem`): 0 safeguarded collisions in 200 rollouts" in text


@pytest.mark.parametrize("key, value", [("seed", 1), ("envs", 3), ("factors", [1.0]), ("rollouts", 10)])
def test_campaigns_of_other_environments_or_seeds_are_refused(key, value):
    with pytest.raises(InputError, match=f"campaign 'b': {key} is"):
        campaigns_markdown(["a", "b"], [campaign([(1.0, 0.9)]), campaign([(1.0, 0.9)], **{key: value})])


def test_the_command_reads_directories_and_refuses_bad_ones(tmp_path):
    for name, data in (("a", campaign([(1.0, 0.9)])), ("b", campaign([(1.0, 0.8)], sampler="cem"))):
        (tmp_path / name).mkdir()
        (tmp_path / name / "campaign.json").write_text(json.dumps(data))
    run = CliRunner().invoke(
        main, ["campaign-table", str(tmp_path / "a"), str(tmp_path / "b"), "--label", "random", "--label", "cem"]
    )
    assert run.exit_code == 0, run.output
    assert "goal (random)" in run.output.splitlines()[0] and "goal (cem)" in run.output.splitlines()[0]
    assert "| 1 | 1 | 1 | 95.00% | 90.00% |" in run.output and "| 80.00% |" in run.output
    old = campaign([(1.0, 0.9)])
    del old["scenarios"][0]["safeguarded"]["risk_bound"]  # a campaign of format version 2
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "campaign.json").write_text(json.dumps(old))
    with pytest.raises(InputError, match="a campaign of an older format"):
        read_campaign(tmp_path / "old")
    # one-line errors with exit 2 through the console script: docs/errors.md rows campaign-table-*


def _drop(path):
    def edit(data):
        *keys, last = path
        d = data
        for k in keys:
            d = d[k]
        del d[last]

    return edit


def _set(path, value):
    def edit(data):
        *keys, last = path
        d = data
        for k in keys:
            d = d[k]
        d[last] = value

    return edit


CORRUPT = {
    "no-total": _drop(("scenarios", 0, "total")),
    "no-q": _drop(("scenarios", 0, "q")),
    "q-string": _set(("scenarios", 0, "q"), "x"),
    "no-collisions": _drop(("scenarios", 0, "safeguarded", "collisions")),
    "rollouts-string": _set(("scenarios", 0, "safeguarded", "rollouts"), "100"),
    "safeguard-list": _set(("safeguard",), [1]),
    "no-scenarios": _set(("scenarios",), []),
}


@pytest.mark.parametrize("name", sorted(CORRUPT))
def test_a_corrupt_campaign_json_is_one_input_error(tmp_path, name):
    """Every figure the table reads is checked where the file is read: a missing or odd one is one InputError line
    (it was an internal error, a KeyError or AttributeError, or a table of NaN for a campaign with no scenarios)."""
    data = campaign([(1.0, 0.9)])
    CORRUPT[name](data)
    (tmp_path / "campaign.json").write_text(json.dumps(data))
    with pytest.raises(InputError, match=str(tmp_path / "campaign.json")):
        read_campaign(tmp_path)


def test_campaigns_with_other_scenario_rows_are_refused_not_zipped():
    """The rows are paired in order: campaigns whose scenario lists differ (a partial or edited campaign.json) would
    be paired wrongly or silently cut to the shorter one."""
    a = campaign([(1.0, 0.9), (2.0, 0.8)])
    with pytest.raises(InputError, match="campaign 'b': scenarios"):
        campaigns_markdown(["a", "b"], [a, campaign([(1.0, 0.9)])])
    with pytest.raises(InputError, match="campaign 'b': scenarios"):
        campaigns_markdown(["a", "b"], [a, campaign([(1.0, 0.9), (3.0, 0.8)])])


@pytest.mark.parametrize("label", ["", "a|b", "two\nlines"])
def test_labels_that_break_the_table_are_refused(tmp_path, label, capsys):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "campaign.json").write_text(json.dumps(campaign([(1.0, 0.9)])))
    from safeguard_core.cli import run

    assert run(["campaign-table", str(tmp_path / "a"), "--label", label]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --label:") and err.count("\n") == 1, err


def test_campaigns_of_another_robot_or_planner_are_refused(tmp_path):
    """Side by side needs the same robot, task, world and planner (baseline_fingerprint): a quadrotor campaign with
    the rover's seeds and sizes is refused, not paired row by row."""
    a = campaign([(1.0, 0.9)])
    b = campaign([(1.0, 0.8)], baseline_fingerprint="quadrotor456789ab")
    with pytest.raises(InputError, match="baseline_fingerprint .* the same robot, task, world and planner"):
        campaigns_markdown(["rover", "quadrotor"], [a, b])


def test_campaign_json_must_be_a_bounded_regular_file(tmp_path, monkeypatch):
    from safeguard_core.experiments import campaign as campaign_module

    (tmp_path / "fifo").mkdir()
    os.mkfifo(tmp_path / "fifo" / "campaign.json")  # reading it would block for ever
    with pytest.raises(InputError, match="expected a regular file"):
        read_campaign(tmp_path / "fifo")
    (tmp_path / "big").mkdir()
    (tmp_path / "big" / "campaign.json").write_text(json.dumps(campaign([(1.0, 0.9)])))
    monkeypatch.setattr(campaign_module, "MAX_CAMPAIGN_JSON_BYTES", 100)
    with pytest.raises(InputError, match="expected a campaign.json of at most"):
        read_campaign(tmp_path / "big")
