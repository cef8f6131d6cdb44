"""SUMO traffic-signal support: the sumo-rl adapter, the signal graph, seeds, trip statistics, reference controllers
and a few training steps of a team on RESCO's grid4x4 (short episodes: a few seconds of SUMO in all)."""

from __future__ import annotations

import os

import networkx as nx
import numpy as np
import pytest

sumo = pytest.importorskip("sb3_deco_envs.sumo", reason="needs sumo-rl and SUMO: pip install sb3_deco[sumo]")

from sb3_deco import DecoTeam, QDeco  # noqa: E402
from sb3_deco_envs import sumo_control, sumo_graph  # noqa: E402

GRID_NET = os.path.join(sumo.NETS, "RESCO", "grid4x4", "grid4x4.net.xml")
#: sumo-rl's 2x2 grid (4 signals): cheap episodes for the tests that need several
SMALL = (os.path.join(sumo.NETS, "2x2grid", "2x2.net.xml"), os.path.join(sumo.NETS, "2x2grid", "2x2.rou.xml"))
SECONDS = 30  # 6 steps of 5 s


def small_env(**kwargs):
    return sumo.SumoParallelEnv(*SMALL, num_seconds=SECONDS, sumo_warnings=False, **kwargs)


def episode(env, act, seed=None):
    """:return: the stacked observations of one whole episode and its last infos (the simulation ends closed)"""
    obs, _ = env.reset() if seed is None else env.reset(seed=seed)
    rows = [np.concatenate([obs[a] for a in env.possible_agents])]
    while env.agents:
        obs, _, _, _, infos = env.step(act(obs))
        rows.append(np.concatenate([obs[a] for a in env.possible_agents]))
    return np.array(rows), infos


def cycling(obs):
    return {a: i % 2 for i, a in enumerate(obs)}


def test_grid4x4_spaces_and_parallel_api():
    from pettingzoo.test import parallel_api_test

    env = sumo.grid4x4(num_seconds=10, sumo_warnings=False)
    assert env.possible_agents == [f"{c}{r}" for c in "ABCD" for r in range(4)]
    assert all(env.action_space(a).n == 8 and env.observation_space(a).shape == (33,) for a in env.possible_agents)
    parallel_api_test(env, num_cycles=10)
    assert not env.simulation_running  # the last step closed the simulation (trip statistics are read then)
    env.close()


def test_bridge_and_adapter_match_sumo_rls_own_parallel_env():
    # sumo-rl's own PettingZoo env fails on PettingZoo >= 1.25 without the bridge; with it, the adapter's
    # observations and rewards equal sumo-rl's, step for step, at the same SUMO seed.
    import sumo_rl

    actions = [{a: (t + i) % 4 for i, a in enumerate(["1", "2", "5", "6"])} for t in range(SECONDS // 5)]
    theirs = sumo_rl.parallel_env(
        net_file=SMALL[0], route_file=SMALL[1], num_seconds=SECONDS, sumo_warnings=False, sumo_seed=7
    )
    obs, _ = theirs.reset(seed=7)
    expected = [(obs, None)]
    for step in actions:
        obs, rewards, _, _, _ = theirs.step(step)
        expected.append((obs, rewards))
    theirs.close()
    ours = small_env()
    obs, _ = ours.reset(seed=7)
    got = [(obs, None)]
    for step in actions:
        obs, rewards, _, truncated, _ = ours.step(step)
        got.append((obs, rewards))
    assert all(truncated.values())
    for (o1, r1), (o2, r2) in zip(expected, got, strict=True):
        assert all(np.array_equal(o1[a], o2[a]) for a in ours.possible_agents)
        assert r1 == r2
    ours.close()


def test_seeds_reproduce_episodes_and_reach_sumo():
    env = small_env()
    first, first_info = episode(env, cycling, seed=3)
    drawn, drawn_info = episode(env, cycling)  # an unseeded reset draws its SUMO seed from the seeded stream
    again, again_info = episode(env, cycling, seed=3)
    drawn_again, _ = episode(env, cycling)
    env.close()
    assert np.array_equal(first, again) and first_info == again_info
    assert np.array_equal(drawn, drawn_again)
    # Another SUMO seed gives another episode (vehicles' speed factors are drawn by SUMO).
    assert not (np.array_equal(first, drawn) and first_info == drawn_info)


def test_read_tripinfo_on_a_hand_written_file(tmp_path):
    path = tmp_path / "tripinfo.xml"
    path.write_text(
        "<tripinfos>\n"
        '  <tripinfo id="a" depart="0.00" departDelay="1.00" arrival="50.00" duration="50.00" waitingTime="4.00"'
        ' timeLoss="10.00"/>\n'
        '  <tripinfo id="b" depart="20.00" departDelay="0.00" arrival="-1.00" duration="10.00" waitingTime="0.00"'
        ' timeLoss="2.00" vaporized="end"/>\n'
        '  <tripinfo id="c" depart="-1" departDelay="7.00" arrival="-1.00" duration="0.00" waitingTime="0.00"'
        ' timeLoss="0.00" vaporized="end"/>\n'
        "</tripinfos>\n"
    )
    stats = sumo.read_tripinfo(str(path))
    # Trip time and waiting over the two departed vehicles; delay (timeLoss + departDelay) over all three.
    assert stats["trip_time"] == pytest.approx(30.0)
    assert stats["waiting_time"] == pytest.approx(2.0)
    assert stats["delay"] == pytest.approx((11.0 + 2.0 + 7.0) / 3)
    assert (stats["vehicles_arrived"], stats["vehicles_running"], stats["vehicles_undeparted"]) == (1, 1, 1)


def test_signal_graph_of_grid4x4_is_the_4x4_grid():
    graph = sumo_graph.signal_graph(GRID_NET)
    assert sorted(graph.nodes) == sorted(f"{c}{r}" for c in "ABCD" for r in range(4))
    assert graph.number_of_edges() == 24
    grid = nx.relabel_nodes(nx.grid_2d_graph(4, 4), {(i, j): "ABCD"[i] + str(j) for i in range(4) for j in range(4)})
    assert {frozenset(e) for e in graph.edges} == {frozenset(e) for e in grid.edges}
    assert graph.has_edge("A0", "A1") and graph.has_edge("A0", "B0") and not graph.has_edge("A0", "B1")
    assert graph.degree("B1") == 4 and graph.degree("D3") == 2
    import sumolib

    net = sumolib.net.readNet(GRID_NET)
    assert graph["A0"]["A1"]["length"] == pytest.approx(
        min(net.getEdge("A0A1").getLength(), net.getEdge("A1A0").getLength())
    )
    assert sumo_graph.signal_graph(GRID_NET, max_length=1.0).number_of_edges() == 0


def test_signal_graph_links_through_unsignalised_junctions():
    # B1 not an agent: its junction is passed through, so its four neighbours become linked pairwise (6 new links,
    # 4 lost), A1-C1 by the two roads through B1.
    agents = [f"{c}{r}" for c in "ABCD" for r in range(4) if f"{c}{r}" != "B1"]
    graph = sumo_graph.signal_graph(GRID_NET, agents=agents)
    assert "B1" not in graph and graph.number_of_edges() == 24 - 4 + 6
    for pair in [("A1", "C1"), ("B0", "B2"), ("A1", "B0"), ("A1", "B2"), ("C1", "B0"), ("C1", "B2")]:
        assert graph.has_edge(*pair)
    full = sumo_graph.signal_graph(GRID_NET)
    assert graph["A1"]["C1"]["length"] == pytest.approx(full["A1"]["B1"]["length"] + full["B1"]["C1"]["length"])
    with pytest.raises(ValueError, match="control no junction"):
        sumo_graph.signal_graph(GRID_NET, agents=["A0", "nope"])


def test_fixed_time_runs_the_networks_own_programme():
    import sumolib

    env = small_env(fixed_ts=True)
    program = sumolib.net.readNet(SMALL[0], withPrograms=True).getTLS("1").getPrograms()
    phases = next(iter(program.values())).getPhases()
    ends = np.cumsum([p.duration for p in phases])
    act = sumo_control.FixedTimePolicy(env)
    env.reset(seed=0)
    checked = 0
    while env.agents:
        time_now = env.sumo_env.sim_step
        expected = phases[int(np.searchsorted(ends, time_now % ends[-1], side="right"))].state
        assert env.sumo_env.sumo.trafficlight.getRedYellowGreenState("1") == expected
        checked += 1
        _, _, _, _, infos = env.step(act({a: None for a in env.agents}))
    assert checked == SECONDS // 5
    assert all(np.isfinite(infos["1"][k]) for k in ("trip_time", "delay", "waiting_time"))
    with pytest.raises(ValueError, match="fixed_ts=True"):
        sumo_control.FixedTimePolicy(small_env())
    env.close()


def test_max_pressure_picks_the_phase_of_largest_pressure_and_yields_trip_statistics():
    import sumolib

    env = sumo.SumoParallelEnv(*SMALL, num_seconds=150, sumo_warnings=False)
    policy = sumo_control.MaxPressurePolicy(env)
    net = sumolib.net.readNet(SMALL[0], withPrograms=True)
    obs, _ = env.reset(seed=1)
    hold = {"1": 2, "2": 0, "5": 2, "6": 0}  # queues build up on both sides of some signals
    for _ in range(24):
        obs, *_ = env.step(hold)
    lane = env.sumo_env.sumo.lane
    actions = policy(obs)
    downstream_queue, switches = 0, 0
    for agent in env.possible_agents:
        # Independently: the net's green phases (as sumo-rl keeps them) and its connections by link index.
        links: dict[int, set] = {}
        for in_lane, out_lane, index in net.getTLS(agent).getConnections():
            links.setdefault(index, set()).add((in_lane.getID(), out_lane.getID()))
        states = [p.state for p in next(iter(net.getTLS(agent).getPrograms().values())).getPhases()]
        greens = [s for s in states if "y" not in s and s.count("r") + s.count("s") != len(s)]
        pressure = []
        for state in greens:
            moves = {m for k, c in enumerate(state) if c in "Gg" for m in links.get(k, ())}
            pressure.append(sum(lane.getLastStepHaltingNumber(i) - lane.getLastStepHaltingNumber(o) for i, o in moves))
            downstream_queue += sum(lane.getLastStepHaltingNumber(o) for _, o in moves)
        assert np.array_equal(policy.pressures(agent), pressure)
        current = env.sumo_env.traffic_signals[agent].green_phase
        assert pressure[actions[agent]] == max(pressure)
        assert actions[agent] == current or pressure[current] < max(pressure)
        switches += actions[agent] != current
    assert downstream_queue > 0 and switches > 0  # the outgoing queues and a phase change are exercised
    while env.agents:
        obs, _, _, _, infos = env.step(policy(obs))
    stats = infos["1"]
    assert stats["vehicles_arrived"] + stats["vehicles_running"] > 0 and stats["delay"] >= 0
    env.close()


def test_evaluate_trips_gives_trip_statistics_per_episode():
    env = small_env()
    stats = sumo_control.evaluate_trips(env, sumo_control.MaxPressurePolicy(env), n_episodes=2, seed=5)
    env.close()
    _, infos = episode(env, cycling, seed=5)  # a closed env starts afresh, its trip statistics included
    env.close()
    assert all(np.isfinite(infos["1"][k]) for k in ("trip_time", "delay", "waiting_time"))
    summary = sumo_control.trip_summary(stats)
    assert stats.lengths.tolist() == [SECONDS // 5] * 2
    assert all(len(stats.info_final[k]) == 2 for k in sumo.TRIP_KEYS)
    assert summary["delay_mean"] == pytest.approx(stats.info_final["delay"].mean())


def test_team_evaluation_records_the_trip_statistics_and_network_metrics():
    team = DecoTeam(QDeco, small_env, nx.cycle_graph(["1", "2", "6", "5"]), n_envs=1, n_steps=6, seed=0)
    team.close()  # libsumo: the training env's simulation ends before the evaluation env starts
    stats = team.evaluate_episodes(n_episodes=1, seed=5)
    team.close()
    # Independently: the same greedy policy on a fresh env, read off its infos.
    env = small_env()
    obs, _ = env.reset(seed=5)
    waiting = []
    while env.agents:
        obs, _, _, _, infos = env.step(team.predict(obs, deterministic=True)[0])
        waiting.append(infos["1"]["system_mean_waiting_time"])
    env.close()
    for key in ("delay", "trip_time", "waiting_time", "vehicles_arrived"):
        assert stats.info_final[key][0] == pytest.approx(infos["1"][key])
    assert np.isfinite(stats.info_final["delay"][0]) and stats.info_final["trip_time"][0] > 0
    assert stats.info_sums["system_mean_waiting_time"][0] == pytest.approx(sum(waiting))
    assert stats.info_final["system_mean_speed"][0] == pytest.approx(infos["1"]["system_mean_speed"])


@pytest.mark.skipif(not sumo.USES_LIBSUMO, reason="libsumo's one-simulation limit")
def test_libsumo_refuses_a_second_running_simulation():
    env = small_env()
    env.reset(seed=0)
    with pytest.raises(RuntimeError, match="one SUMO simulation per process"):
        small_env()
    with pytest.raises(RuntimeError, match="one SUMO simulation per process"):
        sumo.grid4x4(num_seconds=10)
    env.close()
    small_env().close()  # free again once the first is closed
    assert sumo.copies_kwargs(4) == {"n_envs": 4, "env_workers": 4} and sumo.copies_kwargs(1)["env_workers"] == 0


def test_team_trains_saves_loads_and_predicts_on_grid4x4(tmp_path, one_torch_thread):
    factory = sumo.resco_factory("grid4x4", num_seconds=400, sumo_warnings=False)
    graph = sumo_graph.signal_graph(GRID_NET)
    team = DecoTeam(QDeco, factory, graph, n_envs=1, n_steps=16, seed=0)
    team.learn(32)
    assert team.num_timesteps == 32
    obs = {a: team.joint_env.obs[a][0] for a in team.agents}
    team.close()  # libsumo: the training simulation ends before another env starts
    team.save(str(tmp_path / "team"))
    loaded = DecoTeam.load(str(tmp_path / "team"), env=factory)
    first, _ = team.predict(obs, deterministic=True)
    again, _ = loaded.predict(obs, deterministic=True)
    loaded.close()
    assert set(first) == set(team.agents)
    assert all(int(first[a]) == int(again[a]) and 0 <= int(first[a]) < 8 for a in team.agents)
