"""District energy on CityLearn (sb3_deco_envs.citylearn): the install, the env's API, its rewards and windows, and
a team trained on it through the Python API and the command line, on short episodes."""

from __future__ import annotations

import copy
import functools
import json
import re
import socket
from importlib.metadata import version
from pathlib import Path

import gymnasium
import networkx as nx
import numpy as np
import pandas as pd
import pytest
from pettingzoo.test import parallel_api_test

from sb3_deco import DecoTeam, QDeco, VIndependent
from sb3_deco.cli import main
from sb3_deco.common.team.diagnostics import own_direction_r2
from sb3_deco.env_registry import registered_envs
from sb3_deco_envs import citylearn_data
from sb3_deco_envs.citylearn import KPIS, CityLearnDistrict, district_graph, env_graph, parallel_env

ROOT = Path(__file__).resolve().parents[1]
AGENTS = [f"building_{i}" for i in range(5)]
# Two-day training windows before a two-day held-out period: 47 steps an episode.
SHORT = {"episode_days": 2, "eval_days": 2}


def random_actions(env: CityLearnDistrict, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32) for a in env.possible_agents}


def test_the_installed_citylearn_is_the_one_the_makefile_installs_on_this_stack():
    recipe = (ROOT / "Makefile").read_text()
    (line,) = [line for line in recipe.splitlines() if "citylearn==" in line]
    assert "--no-deps" in line, "citylearn's own pins conflict with this stack: it must be installed with --no-deps"
    assert version("citylearn") == re.search(r"citylearn==([\w.]+)", line).group(1)
    # The stack it was checked on, which its metadata refuses (gymnasium<=0.28.1, numpy<2).
    assert int(gymnasium.__version__.split(".")[0]) >= 1 and int(np.__version__.split(".")[0]) >= 2
    assert registered_envs()["citylearn"] == "sb3_deco_envs.citylearn:parallel_env"


def test_the_data_ship_with_the_package_and_name_only_local_files(monkeypatch):
    for dataset, n in citylearn_data.DATASETS.items():
        schema = citylearn_data.load_schema(dataset)
        assert len(schema["buildings"]) == n and Path(schema["root_directory"]) == citylearn_data.DATA_DIR
        for building in schema["buildings"].values():
            for key in ("energy_simulation", "weather", "carbon_intensity", "pricing"):
                assert (citylearn_data.DATA_DIR / building[key]).is_file()
    assert (citylearn_data.DATA_DIR / "LICENSE").is_file() and (citylearn_data.DATA_DIR / "README.md").is_file()
    with pytest.raises(ValueError, match="dataset must be one of"):
        parallel_env(dataset="citylearn_challenge_2021")

    def no_network(*args, **kwargs):
        raise AssertionError("the CityLearn env reached for the network")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    env = parallel_env(**SHORT)
    env.reset(seed=0)
    while env.agents:
        *_, infos = env.step({a: np.zeros(1, np.float32) for a in AGENTS})
    assert set(KPIS) <= set(infos["building_0"])


def test_it_passes_the_parallel_api_test():
    env = parallel_env(**SHORT)
    parallel_api_test(env, num_cycles=60)
    assert env.possible_agents == AGENTS
    assert env.observation_space("building_0").shape == (28,) and env.action_space("building_0").shape == (1,)


def test_reset_seeds_the_training_window_and_the_episode():
    a, b = parallel_env(**SHORT), parallel_env(**SHORT)
    windows = set()
    for seed in range(6):
        obs_a, _ = a.reset(seed=seed)
        obs_b, _ = b.reset(seed=seed)
        assert a.window == b.window and all(np.array_equal(obs_a[k], obs_b[k]) for k in AGENTS)
        windows.add(a.window)
    assert len(windows) > 1  # different seeds draw different windows
    rng = np.random.default_rng(0)
    for _ in range(5):
        actions = random_actions(a, rng)
        _, r_a, _, _, _ = a.step(actions)
        _, r_b, _, _, _ = b.step(actions)
        assert r_a == r_b


def test_the_evaluation_period_is_never_in_a_training_window():
    first_eval, last_eval = citylearn_data.eval_window(28)
    assert (first_eval, last_eval) == (8760 - 28 * 24, 8759)
    starts = citylearn_data.train_start_days(14, 28)
    # The latest training window ends the hour before the evaluation period; the earliest starts the year.
    assert citylearn_data.day_window(starts[-1], 14)[1] == first_eval - 1
    assert citylearn_data.day_window(starts[0], 14)[0] == 0
    rng = np.random.default_rng(0)
    drawn = [citylearn_data.draw_window(rng, "train", 14, 28) for _ in range(2000)]
    assert max(last for _, last in drawn) < first_eval and min(first for first, _ in drawn) >= 0
    assert all(last - first + 1 == 14 * 24 for first, last in drawn)
    # The evaluation split runs that period whatever the seed, as CityLearn's own episode.
    env = parallel_env(split="eval", **SHORT)
    for seed in (0, 1):
        env.reset(seed=seed)
        cl = env.citylearn_env.episode_tracker
        assert env.window == citylearn_data.eval_window(2)
        assert (cl.episode_start_time_step, cl.episode_end_time_step) == env.window


@functools.cache
def hourly_series() -> tuple[np.ndarray, np.ndarray]:
    """The year's hourly electricity price and carbon intensity, read from the shipped files."""
    price = pd.read_csv(citylearn_data.DATA_DIR / "pricing.csv.gz")["electricity_pricing"].to_numpy()
    return price, pd.read_csv(citylearn_data.DATA_DIR / "carbon_intensity.csv.gz")["carbon_intensity"].to_numpy()


def independent_accounts(env: CityLearnDistrict, t: int) -> tuple[np.ndarray, np.ndarray]:
    """Each building's net consumption and bill at hour ``t`` of the episode, from the shipped price and carbon
    files and CityLearn's building-level net consumption (not the env's accounts)."""
    row = env.window[0] + t
    price, carbon = hourly_series()
    price, carbon = price[row], carbon[row]
    load = np.array([b.net_electricity_consumption[t] for b in env.citylearn_env.buildings], np.float64)
    imports = np.maximum(load, 0.0)
    return load, price * imports + env.emission_weight * carbon * imports


def test_the_coupled_rewards_mean_is_the_district_cost_and_the_private_rewards_are_the_bills():
    coupled, private = parallel_env(reward="coupled", **SHORT), parallel_env(reward="private", **SHORT)
    coupled.reset(seed=3)
    private.reset(seed=3)
    rng = np.random.default_rng(1)
    previous = None
    for t in range(30):
        actions = random_actions(coupled, rng)
        _, r_c, _, _, info_c = coupled.step(actions)
        _, r_p, _, _, _ = private.step(actions)
        load, bill = independent_accounts(coupled, t)
        district = load.sum()
        ramp = 0.0 if previous is None else abs(district - previous)
        previous = district
        cost = bill.sum() + 0.25 * ramp + 0.15 * max(district, 0.0) ** 2 / 5  # the default prices
        assert np.mean([r_c[a] for a in AGENTS]) == pytest.approx(-cost / 5, rel=1e-6, abs=1e-9)
        assert info_c["building_2"]["district_cost"] == pytest.approx(cost, rel=1e-6, abs=1e-9)
        assert [r_p[a] for a in AGENTS] == pytest.approx(list(-bill), rel=1e-6, abs=1e-9)


def test_one_buildings_battery_changes_the_others_coupled_reward_only():
    returns = {}
    for reward in ("private", "coupled"):
        for charge in (0.0, 1.0):  # building 0 idles, or charges its battery (empty at the start) at full power
            env = parallel_env(reward=reward, **SHORT)
            env.reset(seed=5)
            actions = {a: np.zeros(1, np.float32) for a in AGENTS}
            actions["building_0"] = np.array([charge], np.float32)
            returns[reward, charge] = sum(env.step(actions)[1]["building_1"] for _ in range(4))
    assert returns["private", 0.0] == returns["private", 1.0]
    assert returns["coupled", 0.0] != pytest.approx(returns["coupled", 1.0], rel=1e-3)


def test_kpis_at_the_episodes_end_are_one_without_control_and_the_state_holds_every_building():
    env = parallel_env(split="eval", **SHORT)
    obs, _ = env.reset(seed=0)
    state = env.state()
    assert env.state_space.contains(state) and state.shape == (24 + 4 * 5,)
    own = own_features(env)
    for i, a in enumerate(AGENTS):  # each building's own features (load, solar, charge, net), in the state
        assert np.array_equal(state[24 + 4 * i : 28 + 4 * i], obs[a][own])
    steps = 0
    while env.agents:  # the batteries idle: the episode is its own no-control baseline
        _, _, terms, truncs, infos = env.step({a: np.zeros(1, np.float32) for a in AGENTS})
        steps += 1
        assert set(KPIS).isdisjoint(infos["building_0"]) or not env.agents
    assert steps == 2 * 24 - 1 and all(truncs.values()) and not any(terms.values())
    for key in KPIS:
        assert infos["building_3"][key] == pytest.approx(1.0, abs=1e-6), key


def own_features(env: CityLearnDistrict) -> list[int]:
    names = env.observation_names[0]
    return [
        names.index(n)
        for n in ("non_shiftable_load", "solar_generation", "electrical_storage_soc", "net_electricity_consumption")
    ]


def test_the_graph_is_complete_for_five_buildings_and_a_feeder_tree_for_seventeen():
    assert nx.utils.graphs_equal(district_graph(5), nx.complete_graph(5))
    tree = district_graph(17)
    assert nx.is_tree(tree) and tree.number_of_nodes() == 17 and max(d for _, d in tree.degree) == 3
    assert sorted(env_graph(parallel_env(**SHORT)).nodes) == sorted(AGENTS)
    big = parallel_env(dataset="citylearn_challenge_2022_phase_all", **SHORT)
    assert len(big.possible_agents) == 17 and nx.is_tree(big.graph)


def test_a_team_trains_in_worker_processes_saves_loads_and_evaluates_on_the_held_out_period(tmp_path):
    train = lambda: parallel_env(reward="coupled", **SHORT)  # noqa: E731
    graph = district_graph(5)
    for algo, workers in ((QDeco, 2), (VIndependent, 0)):
        team = DecoTeam(
            algo, train, graph, n_envs=2, config={"env_workers": workers}, n_steps=32, batch_size=32, seed=0
        )
        team.learn(64)
        assert team.num_timesteps == 64
        team.save(str(tmp_path / algo.__name__))
        team.close()
        held_out = DecoTeam.load(str(tmp_path / algo.__name__), env=lambda: parallel_env(split="eval", **SHORT))
        stats = held_out.evaluate_episodes(n_episodes=1, seed=0)
        assert stats.lengths[0] == 47
        assert stats.info_sums["district_cost"][0] == pytest.approx(-5 * stats.returns[0], rel=1e-6)
        assert all(np.isfinite(stats.info_final[key][0]) and stats.info_final[key][0] > 0 for key in KPIS)
        if algo.uses_reward_estimator:  # its estimate in each building's own direction, on the held-out period
            scores = own_direction_r2(held_out, n_steps=6, every=3, n_draws=2, seed=0)
            assert set(scores) == set(held_out.models) and all(np.isfinite(v) for v in scores.values())


def test_a_copy_of_the_district_steps_on_as_the_district_would_and_apart_from_it():
    env = parallel_env(reward="coupled", kpis=False, **SHORT)
    env.reset(seed=3)
    env.step({a: np.array([0.5], np.float32) for a in env.agents})
    twin = copy.deepcopy(env)
    actions = {a: np.array([-0.2 * i], np.float32) for i, a in enumerate(env.agents)}
    obs_twin, rewards_twin, *_, infos_twin = twin.step(actions)
    obs, rewards, *_, infos = env.step(actions)
    assert rewards_twin == rewards and infos_twin == infos  # the ramp charge too: it reads the previous hour's load
    assert all(np.array_equal(obs_twin[a], obs[a]) for a in obs)
    twin.step(actions)
    assert twin.citylearn_env.time_step == env.citylearn_env.time_step + 1


def train_on_the_command_line(folder: Path, algo: str, reward: str) -> Path:
    """:return: the run folder of a tiny team trained by ``sb3-deco train`` on short CityLearn windows"""
    kwargs = ["--env-kwargs", "episode_days:2", "eval_days:2", f"reward:{reward}"]
    tiny = ["--timesteps", "64", "--n-envs", "1", "-params", "n_steps:32", "batch_size:32", "--verbose", "0"]
    args = ["train", "--algo", algo, "--env", "citylearn", "--graph", "complete", "-f", str(folder)]
    assert main([*args, *kwargs, *tiny]) == 0
    return folder / f"{algo}_citylearn_1"


def test_the_command_line_trains_and_evaluates_a_team_on_it(tmp_path, capsys):
    run = train_on_the_command_line(tmp_path, "qdeco", "private")
    out = tmp_path / "eval.json"
    assert main(["evaluate", str(run), "--episodes", "2", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert {f"{key} (last step)" for key in KPIS} <= set(result)
    assert result["district_cost (per episode)"]["mean"] > 0


def test_the_command_line_evaluates_a_team_trained_on_the_training_windows_on_the_held_out_period(tmp_path, capsys):
    run = train_on_the_command_line(tmp_path, "vindependent", "coupled")
    out = tmp_path / "held_out.json"
    assert main(["evaluate", str(run), "--episodes", "1", "--env-kwargs", "split:eval", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["env_kwargs"] == {"split": "eval"}
    # The same team through the Python API on the held-out period (the run's keywords and split=eval).
    held_out = DecoTeam.load(str(run / "team"), env=lambda: parallel_env(reward="coupled", split="eval", **SHORT))
    stats = held_out.evaluate_episodes(n_episodes=1, seed=10_000)
    assert result["district_cost (per episode)"]["mean"] == pytest.approx(stats.info_sums["district_cost"][0])
    # ... which is not what the run's own split (a training window) gives.
    assert main(["evaluate", str(run), "--episodes", "1", "--json", str(out)]) == 0
    trained_split = json.loads(out.read_text())["district_cost (per episode)"]["mean"]
    assert trained_split != pytest.approx(stats.info_sums["district_cost"][0])
    capsys.readouterr()
    assert main(["evaluate", str(run), "--episodes", "1", "--env-kwargs", "split:nonesuch"]) == 2
    error = capsys.readouterr().err
    assert "argument --env-kwargs" in error and "split" in error and len(error.strip().splitlines()) == 1


def test_the_reference_controllers_act_as_citylearn_and_their_rules_say_and_serve_as_fixed_policies():
    from citylearn.agents.rbc import BasicBatteryRBC

    from sb3_deco_envs.citylearn_control import CityLearnRBC, SolarPeakRule

    env = parallel_env(split="eval", **SHORT)
    rbc, rule = CityLearnRBC(env), SolarPeakRule(env)
    theirs = BasicBatteryRBC(env.citylearn_env)
    obs, _ = env.reset(seed=0)
    surplus_seen = peak_seen = 0
    while env.agents:
        # CityLearn's own controller on its raw observations gives the actions ours reads off the scaled ones.
        expected = theirs.predict(env.citylearn_env.observations)
        assert [float(rbc(obs)[a][0]) for a in AGENTS] == pytest.approx([a[0] for a in expected])
        actions = rule(obs)
        for i, agent in enumerate(AGENTS):
            building = env.citylearn_env.buildings[i]
            t = env.citylearn_env.time_step
            surplus = building.solar_generation[t] * -1 - building.non_shiftable_load[t]
            hour = env.citylearn_env.observations[i][env.observation_names[i].index("hour")]
            share = min(abs(surplus) / building.electrical_storage.capacity, 1.0)
            want = share if surplus > 0 else (-share if 17 <= hour <= 22 else 0.0)
            assert float(actions[agent][0]) == pytest.approx(want, abs=1e-5)
            assert rule.agent_policy(agent)(obs[agent][None])[0, 0] == actions[agent][0]
            surplus_seen += surplus > 0
            peak_seen += surplus <= 0 and 17 <= hour <= 22
        obs, *_ = env.step(actions)
    assert surplus_seen > 0 and peak_seen > 0
    # A building driven by the rule, outside a team of the other four.
    others = [a for a in AGENTS if a != "building_0"]
    train = lambda: parallel_env(**SHORT)  # noqa: E731
    fixed = {"building_0": rule.agent_policy("building_0")}
    team = DecoTeam(QDeco, train, nx.complete_graph(others), fixed_policies=fixed, n_steps=32, batch_size=32, seed=0)
    team.learn(32)
    assert team.agents == others and team.num_timesteps == 32
