"""The zoo: every env a user is likely to bring, at the env's own default arguments, builds, trains a tiny budget,
saves, loads and predicts.

mpe2's cooperative scenarios (and ``simple_adversary`` / ``simple_tag`` with their adversaries on fixed policies),
PettingZoo's SISL envs (``multiwalker_v10``, ``pursuit_v6``: the two PettingZoo 1.28 ships) and Butterfly's
``pistonball_v6`` (4 and 20 pistons, its default), and the VMAS scenarios a VMAS user tries first. The SISL and
Butterfly envs need ``pymunk``, ``box2d`` and ``pygame``, VMAS needs ``vmas``; a case whose package is missing is
skipped. Only the team's settings are made small (``SMALL``); :data:`ZOO` is also what ``examples/zoo_table.py``
measures.
"""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import networkx as nx
import numpy as np
import pytest
from stable_baselines3.common.torch_layers import NatureCNN

from sb3_deco import DecoTeam, QDeco, VDeco
from sb3_deco.common.agent.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.team.memory import planned_memory, team_memory
from sb3_deco.common.vec_env.batched import is_batched_env
from tests.test_memory import check_estimate, kib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: Small team settings for every case (the env keeps its own defaults).
SMALL = dict(n_steps=32, batch_size=64, n_epochs=1, estimator_batch_size=64, estimator_epochs=1)
#: Pistonball's 457×120 views with the library's CNN at its defaults.
CNN = dict(policy="CnnPolicy")
#: The most resident memory the 20-piston case may reach.
PISTONBALL_20_LIMIT_GIB = 4.0


# Teams are built on one torch thread too (learn runs on one): several threads on a busy 2-core machine slowed the
# networks' orthogonal initialisation twentyfold.
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def no_op(obs: np.ndarray) -> np.ndarray:
    """A fixed policy for MPE adversaries: action 0 (stay) in every copy."""
    return np.zeros(len(obs), dtype=np.int64)


@dataclass(frozen=True)
class ZooEnv:
    """One zoo case: the env at its defaults (``kwargs`` only where it has no default), and the team's settings."""

    name: str
    #: module of a PettingZoo-style ``parallel_env``, or ``"vmas:<scenario>"``
    module: str
    algo: type[DecoOnPolicyAlgorithm]
    budget: int = 128
    n_envs: int = 1
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    team_kwargs: dict[str, Any] = field(default_factory=dict)
    #: env agents -> fixed policy
    fixed: tuple[str, ...] = ()
    #: packages that must be importable
    requires: tuple[str, ...] = ()

    def make(self) -> Any:
        """:return: a factory of the ParallelEnv, or a batched env (VMAS)"""
        if self.module.startswith("vmas:"):
            from sb3_deco_envs.vmas_env import VmasEnv

            return VmasEnv(self.module.split(":", 1)[1], **self.env_kwargs)
        module = importlib.import_module(self.module)
        return lambda: module.parallel_env(**self.env_kwargs)

    def fixed_policies(self) -> dict[str, Callable] | None:
        return {a: no_op for a in self.fixed} or None


def _mpe(name: str, algo: type[DecoOnPolicyAlgorithm] = QDeco, **kw: Any) -> ZooEnv:
    return ZooEnv(name, f"mpe2.{name}", algo, n_envs=2, **kw)


def _vmas(scenario: str, algo: type[DecoOnPolicyAlgorithm] = VDeco) -> ZooEnv:
    return ZooEnv(
        f"vmas_{scenario}", f"vmas:{scenario}", algo, budget=256, team_kwargs={"n_steps": 16}, requires=("vmas",)
    )


ZOO = [
    _mpe("simple_v3"),
    _mpe("simple_spread_v4"),
    _mpe("simple_reference_v3"),
    _mpe("simple_speaker_listener_v4", VDeco),
    _mpe("simple_formation_v2"),
    _mpe("simple_line_v2", VDeco),
    _mpe("collect_treasure_v1"),
    _mpe("simple_adversary_v3", fixed=("adversary_0",)),
    _mpe("simple_tag_v4", VDeco, fixed=("adversary_0", "adversary_1", "adversary_2")),
    ZooEnv("multiwalker_v10", "pettingzoo.sisl.multiwalker_v10", VDeco, budget=192, n_envs=2, requires=("Box2D",)),
    ZooEnv("pursuit_v6", "pettingzoo.sisl.pursuit_v6", QDeco, budget=64, requires=("pygame",)),
    ZooEnv(
        "pistonball_v6_4",
        "pettingzoo.butterfly.pistonball_v6",
        VDeco,
        budget=32,
        env_kwargs={"n_pistons": 4},
        team_kwargs={**CNN, "n_steps": 16},
        requires=("pymunk", "pygame"),
    ),
    ZooEnv(
        "pistonball_v6_20",
        "pettingzoo.butterfly.pistonball_v6",
        VDeco,
        budget=16,
        team_kwargs={**CNN, "n_steps": 8},
        requires=("pymunk", "pygame"),
    ),
    _vmas("balance"),
    _vmas("navigation", QDeco),
    _vmas("transport"),
    _vmas("wheel"),
    _vmas("simple_spread"),
]
#: Cases run in a subprocess, to measure their peak resident memory alone.
IN_SUBPROCESS = {"pistonball_v6_20"}


def team_graph(agents: list[str]) -> nx.Graph:
    """:return: a ring over the team's agents (a path for two, one node for one)"""
    return nx.cycle_graph(agents) if len(agents) >= 3 else nx.path_graph(agents)


def build_team(case: ZooEnv, seed: int = 0, small: bool = True, **overrides: Any) -> DecoTeam:
    """
    :param small: the small settings (``SMALL`` and the case's); else the library's defaults
    :return: the case's team, untrained (``overrides`` replace team settings)
    """
    env = case.make()
    agents = list(env.possible_agents if is_batched_env(env) else env().possible_agents)
    graph = team_graph([a for a in agents if a not in case.fixed])
    kwargs = {**(SMALL | case.team_kwargs if small else {}), **overrides}
    return DecoTeam(
        case.algo, env, graph, n_envs=case.n_envs, seed=seed, fixed_policies=case.fixed_policies(), **kwargs
    )


def run_case(case: ZooEnv, folder: str, measure: bool = False) -> dict[str, Any]:
    """
    Build, train ``case.budget`` joint steps, save, load and predict.

    :param measure: also return the memory guard's estimate (bytes) and the peak resident KiB once trained
    :return: what the test checks
    """
    team = build_team(case)
    estimate = team_memory(planned_memory(list(team.models.values()), case.budget))
    team.learn(case.budget)
    trained_kib = kib()
    team.save(folder)
    env = case.make()
    loaded = DecoTeam.load(folder, env=env, fixed_policies=case.fixed_policies())
    probe = loaded._eval_env()
    obs, _ = probe.reset(seed=0)
    before, _ = team.predict(obs, deterministic=True)
    after, _ = loaded.predict(obs, deterministic=True)
    agreed = all(np.array_equal(before[a], after[a]) for a in obs)
    valid = all(probe.action_space(a).contains(np.asarray(after[a], dtype=probe.action_space(a).dtype)) for a in obs)
    probe.step(after)
    replays = {a: getattr(m, "estimator", None) for a, m in team.models.items()}
    replay_rows = {a: len(e.replay["inputs"]) for a, e in replays.items() if e is not None and e.replay is not None}
    measured = {"estimate": estimate, "trained_kib": trained_kib} if measure else {}
    return {
        **measured,
        "num_timesteps": team.num_timesteps,
        "episodes": len(team.ep_info_buffer),
        "agreed": agreed,
        "valid": valid,
        "agents": sorted(obs),
        "replay_rows": max(replay_rows.values(), default=0),
    }


def _require(case: ZooEnv) -> None:
    for package in case.requires:
        pytest.importorskip(package)


def check_result(case: ZooEnv, result: dict[str, Any]) -> None:
    assert result["num_timesteps"] >= case.budget
    assert result["agreed"], "the loaded team predicts what the trained one does"
    assert result["valid"], "every predicted action lies in the agent's action space"
    assert result["replay_rows"] <= case.budget, "the reward replays hold what was written, not 100k rows"


@pytest.mark.parametrize("case", [c for c in ZOO if c.name not in IN_SUBPROCESS], ids=lambda c: c.name)
def test_zoo_env_trains_saves_loads_and_predicts_at_its_defaults(case, tmp_path):
    _require(case)
    check_result(case, run_case(case, str(tmp_path / case.name)))


def test_pistonball_with_20_pistons_trains_under_4_gib_as_the_memory_guard_predicts(tmp_path):
    """The 20-piston default, with the library's default CNN, in a subprocess of its own: its peak resident memory
    (training, then a second team loaded from the save) is the figure checked; the memory guard's estimate is
    compared with what training added to the process's baseline (:mod:`tests.test_memory`)."""
    case = next(c for c in ZOO if c.name == "pistonball_v6_20")
    _require(case)
    code = (
        "import json, sys, torch; torch.set_num_threads(1); from tests.test_zoo import ZOO, run_case; "
        "from tests.test_memory import kib, warm_up; "
        f"case = next(c for c in ZOO if c.name == {case.name!r}); case.make()().reset(seed=0); warm_up(True); "
        "baseline = kib(); result = run_case(case, sys.argv[1], measure=True); "
        "result.update(baseline_kib=baseline, max_rss_kib=kib()); print(json.dumps(result))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / case.name)], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    check_result(case, result)
    peak_gib = result["max_rss_kib"] / 2**20
    print(f"pistonball_v6 with 20 pistons: peak resident memory {peak_gib:.2f} GiB")
    assert peak_gib < PISTONBALL_20_LIMIT_GIB
    check_estimate("pistonball_v6, 20 pistons", result["baseline_kib"], result["trained_kib"], result["estimate"])


def test_multiwalker_trains_through_falls_at_its_default_terminate_on_fall():
    """PettingZoo's multiwalker fails in ``state()`` once a walker fell; the team no longer reads it there."""
    case = next(c for c in ZOO if c.name == "multiwalker_v10")
    _require(case)
    team = build_team(case).learn(256)
    assert team.joint_env.uses_env_state, "the env's own state() is the global state"
    lengths = [e["l"] for e in team.ep_info_buffer]
    assert lengths and min(lengths) < 500, "episodes ended by a fall (termination), before max_cycles"


def test_an_image_state_is_pooled_as_image_observations_are():
    """pistonball's ``state()`` is a 560×240×3 image: the critics read it pooled to 8×8 per channel, not raw (403,200
    floats per row, which preallocated 161 GB of reward replay)."""
    case = next(c for c in ZOO if c.name == "pistonball_v6_4")
    _require(case)
    team = build_team(case, n_steps=8, estimator_buffer_size=100_000)
    assert team.joint_env.uses_env_state and team.joint_env.state_dim == 3 * 8 * 8
    model = team.models["piston_0"]
    assert model.state_dim == 192 and model.policy.critic[0].in_features == 192
    team.learn(8)
    assert 0 <= model.rollout_buffer.states.min() and model.rollout_buffer.states.max() <= 1
    assert len(model.estimator.replay["inputs"]) == 8, "the replay holds the 8 samples written"


def test_a_team_too_large_for_the_memory_limit_is_refused_before_it_is_built():
    """20 pistons with SB3's NatureCNN, asked for: 19.2M parameters per piston, about 6 GiB with Adam's state (the
    default CNN pools the grid its convolutions leave to 7×7 first: 1.7M)."""
    case = next(c for c in ZOO if c.name == "pistonball_v6_20")
    _require(case)
    with pytest.raises(MemoryError, match=r"memory_limit=4 GiB: networks [0-9.]+ GiB .*features_dim"):
        build_team(case, policy_kwargs={"features_extractor_class": NatureCNN}, config={"memory_limit": 4})
