"""Teams saved by an earlier version of the library load and act as they did when saved.

The folders under ``tests/data/saved_teams/`` and the actions and reward estimates they gave when saved were
written once by ``tests/data/make_saved_teams.py`` and are checked in; a change of the save format, of how a team is
rebuilt, or of the models' layout makes these loads fail or act differently.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from sb3_deco import DecoTeam
from tests.data.make_saved_teams import CASES, env_factory, estimates, probe

ROOT = os.path.join(os.path.dirname(__file__), "data", "saved_teams")
with open(os.path.join(ROOT, "expected.json")) as f:
    EXPECTED = json.load(f)


@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize("safe", [False, True])
def test_a_team_saved_by_an_earlier_version_loads_and_acts_as_saved(name, safe):
    expected = EXPECTED[name]
    team = DecoTeam.load(os.path.join(ROOT, name), env_factory(expected["env_kwargs"]), safe=safe)
    assert type(team.models[team.agents[0]]).__name__ == CASES[name][0].__name__
    assert team.num_timesteps == expected["num_timesteps"]
    actions = probe(team, expected["env_kwargs"])
    for agent, saved in expected["actions"].items():
        # Discrete actions are argmaxes (equal); Box modes and estimates are floats recomputed on this CPU.
        np.testing.assert_allclose(actions[agent], saved, rtol=1e-5, atol=1e-6)
    for agent, saved in expected["estimates"].items():
        np.testing.assert_allclose(estimates(team)[agent], saved, rtol=1e-5, atol=1e-6)
    team.learn(32, reset_num_timesteps=False)
    assert team.num_timesteps == expected["num_timesteps"] + 32
    team.close()
