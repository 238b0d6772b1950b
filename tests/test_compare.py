"""``safeguard compare``: variants of one scenario side by side, checked against independent computations."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from scipy import stats

from safeguard_core import Session
from safeguard_core.analysis.coverage import tail_probability
from safeguard_core.analysis.reach import reach
from safeguard_core.cli import run
from safeguard_core.contract.errors import InputError
from safeguard_core.contract.references import make_references
from safeguard_core.experiments.compare import parse_variant, run_compare
from safeguard_core.scenarios.files import resolve_scenario

VARIANTS = ["set_type.plugin=probzonotope", "set_type.plugin=gaussian"]


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp")
    data = run_compare(None, VARIANTS, str(out), rollouts=60, envs=1, campaign_rollouts=3, workers=1, candidates=40)
    return out, data


def test_half_widths_match_a_closed_form_of_the_sets(compared):
    """Oracle: the half-width of ``c + Gβ ⊕ {y : yᵀΣ⁻¹y <= r²}`` along axis i is ``Σ_j |G_ij| + r √Σ_ii`` (r the
    chi-square radius), computed here from the set's parts, not from its support function."""
    out, data = compared
    session = Session()
    for row, variant in zip(data["variants"], VARIANTS):
        sc = resolve_scenario(None, [variant], session=session)
        st = sc.build(session, ("dynamics", "sensor", "estimator", "controller", "set_type"))
        ref = make_references(st.dynamics, sc.world.start, np.asarray(sc.simulation["reference_params"], float))
        pos = reach(
            ref, st.dynamics, st.sensor, st.estimator, st.controller, st.set_type, sc.m, P0=st.estimator.P0
        ).position
        c, G, E = pos.confidence_parts(sc.m)
        r = float(np.sqrt(stats.chi2.isf(tail_probability(sc.m), 2)))
        S = E @ np.swapaxes(E, -1, -2) / r**2
        closed = np.abs(G).sum(-1) + r * np.sqrt(np.diagonal(S, axis1=-2, axis2=-1))
        per_step = closed.max(-1)
        np.testing.assert_allclose(row["sets"]["half_width_per_step"], per_step, rtol=1e-5, atol=1e-6)
        assert row["sets"]["max_half_width"] == pytest.approx(per_step.max(), rel=1e-6)
        assert row["sets"]["mean_half_width"] == pytest.approx(per_step.mean(), rel=1e-5)


def test_the_gaussian_set_type_is_smaller_and_the_outputs_are_written(compared):
    """The ``gaussian`` type turns each bias generator g into the covariance g gᵀ/3, so its sets are smaller at
    every step with bias (docs/sets.md); the table and the JSON are written and agree."""
    out, data = compared
    pz, ga = data["variants"]
    g, p = np.array(ga["sets"]["half_width_per_step"]), np.array(pz["sets"]["half_width_per_step"])
    assert np.all(g <= p + 1e-12) and g[-1] < 0.9 * p[-1]
    assert json.loads((out / "compare.json").read_text())["variants"][1]["variant"] == VARIANTS[1]
    md = (out / "compare.md").read_text()
    assert f"{pz['sets']['mean_half_width']:.4f}" in md and f"{ga['sets']['mean_half_width']:.4f}" in md
    for row in data["variants"]:
        assert set(row["coverage"]) == {"constant", "corners", "white", "walk"}
        assert row["campaign"]["safeguarded"]["collisions"] == 0


def test_the_campaign_part_is_the_campaign_with_the_same_seed(compared, tmp_path):
    """Same environments and seeds: the variant's campaign equals ``safeguard campaign --factors 1`` run alone."""
    out, data = compared
    assert (
        run(
            [
                "campaign",
                "--set",
                VARIANTS[1],
                "--factors",
                "1",
                "--envs",
                "1",
                "--rollouts",
                "3",
                "--seed",
                "0",
                "--workers",
                "1",
                "--candidates",
                "40",
                "--no-progress",
                "--out",
                str(tmp_path / "c"),
            ]
        )
        == 0
    )
    alone = json.loads((tmp_path / "c" / "campaign.json").read_text())["scenarios"][0]["safeguarded"]
    mine = data["variants"][1]["campaign"]["safeguarded"]
    for key in ("goal_fraction", "failsafe_fraction", "safe_fraction", "collisions", "candidates_per_segment"):
        assert mine[key] == alone[key], key


def test_variant_syntax():
    assert parse_variant("estimator.plugin=ukf; estimator.alpha=0.5") == ("estimator.plugin=ukf", "estimator.alpha=0.5")
    for bad in ("", ";", "estimator", "plugin=ukf"):
        with pytest.raises(InputError, match="--variant: expected"):
            parse_variant(bad)


@pytest.mark.parametrize(
    "kwargs,variant,match",
    [
        ({}, "simulation.reference_params=[5.0, 5.0]", r"\[simulation\] reference_params: expected 2 numbers"),
        ({"rollouts": 10**9}, "set_type.plugin=gaussian", r"--rollouts: expected at most \d+ rollouts"),
        (
            {"campaign_rollouts": 10**8},
            "set_type.plugin=gaussian",
            r"--campaign-rollouts: expected an integer in \[1, ",
        ),
        ({"envs": 10**8}, "set_type.plugin=gaussian", r"--envs: expected an integer in \[1, "),
        ({"candidates": 10**8}, "set_type.plugin=gaussian", r"--candidates: expected an integer in \[0, "),
    ],
)
def test_a_bad_later_variant_or_option_is_refused_before_any_work(tmp_path, kwargs, variant, match):
    """Every variant and option is checked before the first variant's coverage and campaign run: nothing is written
    to --out (no campaign-0 of the good first variant), and the message names compare's own option."""
    out = tmp_path / "out"
    args = dict(rollouts=10, envs=1, campaign_rollouts=1, workers=1, candidates=0)
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        run_compare(None, ["set_type.plugin=probzonotope", variant], str(out), **args)
    assert not out.exists()


def test_a_campaign_dir_that_cannot_be_written_is_refused_before_any_work(tmp_path):
    out = tmp_path / "out"
    (out / "campaign-1").mkdir(parents=True)
    (out / "campaign-1" / "campaign.json").mkdir()  # a directory where an output file belongs
    with pytest.raises(InputError, match="campaign-1"):
        run_compare(None, VARIANTS, str(out), rollouts=10, envs=1, campaign_rollouts=1, workers=1, candidates=0)
    assert sorted(p.name for p in out.iterdir()) == ["campaign-1"]


def test_gain_differences_are_zero_for_the_same_estimator_and_measured_otherwise(compared, tmp_path):
    """The two set-type variants share the estimator: their gains along the reference are identical. A variant
    with another ``P0`` differs, by what the estimator's own gains give (max over steps of the largest entry change
    relative to the first variant's largest entry)."""
    _, data = compared
    for row in data["variants"]:
        assert row["sets"]["gain_difference_to_first"] == {"max": 0.0, "median": 0.0}
    P0 = [4e-4, 4e-4, 1e-4, 0.0]
    out = run_compare(
        None,
        ["estimator.plugin=ekf", f"estimator.P0={P0}"],
        str(tmp_path / "g"),
        rollouts=20,
        envs=1,
        campaign_rollouts=1,
        workers=1,
        candidates=5,
    )
    session = Session()
    Ls = []
    for sets in ([], [f"estimator.P0={P0}"]):
        sc = resolve_scenario(None, sets, session=session)
        st = sc.build(session, ("dynamics", "sensor", "estimator"))
        ref = make_references(st.dynamics, sc.world.start, np.asarray(sc.simulation["reference_params"], float))
        Ls.append(st.estimator.gains(ref, st.estimator.P0)[0])
    rel = np.abs(Ls[1] - Ls[0]).max(axis=(-1, -2)) / np.abs(Ls[0]).max(axis=(-1, -2))
    got = out["variants"][1]["sets"]["gain_difference_to_first"]
    assert got["max"] == pytest.approx(rel.max()) and got["median"] == pytest.approx(np.median(rel))
    assert got["max"] > 1e-3
    assert "estimator gain vs" in (tmp_path / "g" / "compare.md").read_text()


def test_a_later_variants_foreign_journal_is_refused_before_any_work(tmp_path):
    """campaign-1 holds the journal of another campaign (other parameters): refused before variant 0's coverage
    and campaign run, and both directories are left as they were (issue #24: compare checked it only when it got
    there, after minutes of work)."""
    out = tmp_path / "out"
    other = out / "campaign-1"
    assert (
        run(
            [
                "campaign",
                "--factors",
                "1",
                "--envs",
                "1",
                "--rollouts",
                "1",
                "--workers",
                "1",
                "--out",
                str(other),
                "--no-progress",
                "--candidates",
                "0",
            ]
        )
        == 0
    )
    before = {p.name: p.read_bytes() for p in other.iterdir()}
    with pytest.raises(InputError, match=r"campaign-1 holds a campaign with different parameters"):
        run_compare(None, VARIANTS, str(out), rollouts=10, envs=2, campaign_rollouts=1, workers=1, candidates=0)
    assert sorted(p.name for p in out.iterdir()) == ["campaign-1"]
    assert {p.name: p.read_bytes() for p in other.iterdir()} == before


def test_without_out_the_table_is_printed_and_nothing_is_kept(tmp_path, monkeypatch, capsys):
    """``safeguard compare`` without ``--out``: the Markdown table (tightness rows for every variant) on stdout, no
    file in the working directory and no scratch directory left behind."""
    import tempfile

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "scratch"))
    (tmp_path / "scratch").mkdir()
    args = ["compare", "--variant", "set_type.plugin=probzonotope", "--variant", "set_type.order=20"]
    args += ["--rollouts", "60", "--envs", "1", "--campaign-rollouts", "2", "--workers", "1", "--candidates", "40"]
    assert run(args) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| tightness scale, bias `constant`")]
    cells = [c.strip() for c in rows[0].strip("|").split("|")[1:]] if len(rows) == 1 else []
    figure = r"\d+\.\d+ \(\d+\.\d+\) / \d+\.\d+ \(\d+\.\d+\)"  # worst (mean) of position / state sets
    assert len(cells) == 2 and all(re.fullmatch(figure, c) for c in cells), rows
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scratch"] and not any((tmp_path / "scratch").iterdir())
