"""The memory guard against the peak resident memory a team adds to a process, measured in a subprocess.

Each measurement runs in a fresh Python process that imports everything and takes torch's first training step on a
tiny network (torch loads its kernels and the autograd engine then: about 0.1 GiB, 0.15 GiB with a convolution,
that any process training anything holds). Its peak resident memory there (Linux's ``VmHWM``, :func:`kib`) is the
baseline; the team's figure is the peak after building and training it, less that baseline. The guard
(:func:`~sb3_deco.common.team.memory.team_memory` of :func:`~sb3_deco.common.team.memory.planned_memory`, what
``memory_limit`` is checked against) counts what the learners hold, so the two must agree.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import textwrap
from typing import Any

import networkx as nx
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import NatureCNN
from torch import nn

from sb3_deco import DecoTeam, QDeco
from sb3_deco.common.agent.policies import DecoCnnPolicy
from sb3_deco.common.agent.torch_layers import PooledNatureCNN
from sb3_deco_envs.spread_vec import VectorSpread

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: How far the guard may be from the measured figure.
TOLERANCE = 0.2

PREAMBLE = """
import json
import torch
torch.set_num_threads(1)
import networkx as nx
from sb3_deco import DecoTeam, QDeco
from sb3_deco.common.team.memory import planned_memory, team_memory
from sb3_deco_envs.spread_vec import VectorSpread
from tests.test_memory import kib, warm_up

def spread(n_agents, num_envs, n_steps):
    env = VectorSpread(num_envs=num_envs, N=n_agents, continuous_actions=True)
    return lambda: DecoTeam(QDeco, env, nx.cycle_graph(n_agents), seed=0, n_steps=n_steps, n_epochs=1)
"""


def kib() -> int:
    """
    :return: this process's peak resident memory so far, in KiB: Linux's ``VmHWM``, of this program alone
        (``ru_maxrss`` keeps across ``exec`` what the forking process held, here the test process's own size)
    """
    try:
        with open("/proc/self/status") as status:
            return next(int(line.split()[1]) for line in status if line.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def warm_up(image: bool) -> None:
    """torch's first training step, on a tiny network (a convolution first for ``image``): what it loads then
    belongs to the baseline of any process that trains"""
    layers: list[nn.Module] = [nn.Conv2d(3, 4, 3), nn.Flatten(), nn.LazyLinear(2)] if image else [nn.Linear(4, 2)]
    net = nn.Sequential(*layers)
    inputs = th.zeros(2, 3, 8, 8) if image else th.zeros(2, 4)
    net(inputs)
    nn.init.orthogonal_(net[-1].weight)
    optimizer = th.optim.Adam(net.parameters())
    net(inputs).sum().backward()
    optimizer.step()


def measure(body: str) -> dict[str, Any]:
    """
    :param body: code that builds and trains the team(s); it sets ``estimate`` (bytes) where it has one
    :return: ``plain`` (peak KiB after the imports), ``baseline`` (after torch's first step), ``peak`` (at the end)
        and ``estimate``
    """
    code = "\n".join(
        [
            PREAMBLE,
            "plain = kib()",
            "warm_up(False)",
            "baseline = kib()",
            "estimate = None",
            textwrap.dedent(body),
            "print(json.dumps(dict(plain=plain, baseline=baseline, peak=kib(), estimate=estimate)))",
        ]
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def check_estimate(name: str, baseline_kib: int, peak_kib: int, estimate: int) -> None:
    """The guard's ``estimate`` (bytes) is within :data:`TOLERANCE` of the peak the team added over the baseline."""
    added = (peak_kib - baseline_kib) * 1024
    print(
        f"{name}: peak {peak_kib / 2**20:.2f} GiB, baseline {baseline_kib / 2**20:.2f} GiB; the team added "
        f"{added / 2**30:.3f} GiB, the guard says {estimate / 2**30:.3f} GiB"
    )
    assert abs(estimate - added) <= TOLERANCE * added, (name, added, estimate)


#: The Box MLP team: Spread with 8 agents and continuous actions on 32 copies, rollouts of 128 steps.
SPREAD_8 = "spread(8, 32, 128)"
#: Joint steps each team trains: two rollouts.
BUDGET = 8192


@pytest.fixture(scope="module")
def spread_8_alone() -> dict[str, Any]:
    """:return: the measurement of :data:`SPREAD_8` trained alone in its process, with the guard's estimate"""
    planned = f"team = {SPREAD_8}()\nestimate = team_memory(planned_memory(list(team.models.values()), {BUDGET}))"
    return measure(f"{planned}\nteam.learn({BUDGET})")


def test_the_guard_predicts_a_box_mlp_team(spread_8_alone):
    """The rollout buffers, the replays and the stacked update's working memory dominate; the MLPs are small."""
    result = spread_8_alone
    print(f"imports alone: {result['plain'] / 2**20:.2f} GiB")
    check_estimate("VectorSpread, 8 agents, Box actions", result["baseline"], result["peak"], result["estimate"])


def test_a_team_trained_after_others_holds_no_more_than_it_would_alone(spread_8_alone):
    """Teams trained one after another in a function each (as a study script does): each is dropped when its
    function returns, but its learners refer to each other in cycles, which only the garbage collector frees, and
    glibc keeps freed heap memory. Building a team collects and trims first, so the last one's peak is its own
    (three teams before it had added 25 % to it)."""
    body = f"""
        def train(make, steps):
            team = make()
            team.learn(steps)
            return team.num_timesteps
        for n_agents, num_envs in ((3, 128), (4, 64), (6, 48)):
            train(spread(n_agents, num_envs, 64), 64 * num_envs)  # one rollout each
        train({SPREAD_8}, {BUDGET})
    """
    after_others = measure(body)
    alone = spread_8_alone["peak"] - spread_8_alone["baseline"]
    added = after_others["peak"] - after_others["baseline"]
    print(f"the last team alone added {alone / 2**20:.3f} GiB, after three others {added / 2**20:.3f} GiB")
    assert added <= 1.2 * alone


def test_a_closed_team_holds_no_rollout_buffers_and_still_predicts():
    with DecoTeam(QDeco, VectorSpread(num_envs=4, N=3), nx.cycle_graph(3), seed=0, n_steps=8) as team:
        team.learn(32)
        obs = team._eval_env().reset(seed=0)[0]
        before, _ = team.predict(obs, deterministic=True)
    buffer = team.models["agent_0"].rollout_buffer
    assert all(value.size == 0 for value in vars(buffer).values() if isinstance(value, np.ndarray))
    after, _ = team.predict(obs, deterministic=True)
    assert all(np.array_equal(before[a], after[a]) for a in obs), "the policies stay"


def test_the_default_cnn_is_nature_cnn_with_its_grid_pooled_to_the_atari_one():
    """On 84×84 frames it is SB3's NatureCNN, weight for weight; on larger views its linear layer keeps the Atari
    recipe's size; NatureCNN itself when asked for."""
    atari = spaces.Box(0, 255, (4, 84, 84), np.uint8)
    th.manual_seed(0)
    nature = NatureCNN(atari)
    th.manual_seed(0)
    pooled = PooledNatureCNN(atari)
    frames = th.rand(3, 4, 84, 84)
    assert th.equal(nature(frames), pooled(frames))
    assert nature.state_dict().keys() == pooled.state_dict().keys()
    view, action = spaces.Box(0, 255, (3, 120, 120), np.uint8), spaces.Box(-1, 1, (1,), np.float32)
    policies = [
        DecoCnnPolicy(view, action, lambda _: 3e-4, critic_input_dim=4, ortho_init=False, **kwargs)
        for kwargs in ({}, {"features_extractor_class": NatureCNN})
    ]
    default, asked = (p.features_extractor for p in policies)
    assert type(default) is PooledNatureCNN and type(asked) is NatureCNN
    assert default.linear[0].in_features == 64 * 7 * 7 == nature.linear[0].in_features
    assert asked.linear[0].in_features == 64 * 11 * 11, "NatureCNN's grid on 120×120 views"
