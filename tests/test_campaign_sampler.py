"""A campaign records the ``[safeguard]`` section it planned with, and refuses to resume with a different sampler."""

from __future__ import annotations

import pytest

from safeguard_core.contract.errors import InputError
from safeguard_core.experiments import campaign as C
from safeguard_core.scenarios.files import resolve_scenario

SMALL = {"factors": "1", "envs": 1, "rollouts": 2, "seed": 0, "candidates": 10}


def test_campaign_json_names_the_sampler_and_a_resume_with_another_is_refused(tmp_path):
    out = tmp_path / "c"
    cem = resolve_scenario(None, ["safeguard.sampler=cem", "safeguard.sampler_options.elite_fraction=0.3"])
    data = C.run_campaign(cem, workers=1, out=out, progress=False, **SMALL)
    assert data["safeguard"]["sampler"] == "cem"
    assert data["safeguard"]["sampler_options"] == {"elite_fraction": 0.3}
    with pytest.raises(InputError, match="scenario_fingerprint"):
        C.run_campaign(
            resolve_scenario(None, ["safeguard.sampler=random"]), workers=1, out=out, progress=False, **SMALL
        )
