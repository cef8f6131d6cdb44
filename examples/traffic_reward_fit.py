"""How much of a traffic signal's reward a function of the current state and actions can explain, per sumo-rl reward.

Deco's reward estimator ``R(s, a; λ)`` models the team reward ``r̄`` as a function of the joint state and action
(the paper's Eq. 3). This script asks, before any learning, whether such a function exists for each of
sumo-rl's rewards on a RESCO network: it runs uniformly random signal actions for ``--episodes`` hour-long
episodes, fits on all but the last episode and scores on the last (held out), and prints the held-out R² of

- ``r̄`` on the joint observation and one-hot actions ``(s, a)`` (what Deco's estimator reads),
- each signal's own reward ``r^i`` on its own observation and action (the median over signals),

with a ridge regression and with an MLP of Deco's default estimator size (64, 64), beside the lag-1
autocorrelation of ``r̄``. A reward that the current step does not determine (R² near 0) leaves Deco's estimate,
and every TD target built on it, without information about the team::

    python examples/traffic_reward_fit.py --net grid4x4 --episodes 4 --out results/traffic_reward_fit

Writes ``reward_fit_<net>.json`` and ``.png``.
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from gymnasium.spaces import Discrete  # noqa: E402
from study_records import write_json  # noqa: E402
from tune_spread import code_version  # noqa: E402

REWARD_FNS = ("diff-waiting-time", "queue", "pressure", "average-speed")


def collect(net: str, reward_fn: str, episodes: int, num_seconds: int, seed: int) -> dict[str, list[np.ndarray]]:
    """:return: per episode, the joint inputs ``(s, a)`` (T, ·) and each signal's rewards (T, N) under random actions"""
    from sb3_deco_envs import sumo

    env = sumo.resco_env(net, num_seconds=num_seconds, sumo_warnings=False, reward_fn=reward_fn)
    rng = np.random.default_rng(seed)
    agents = env.possible_agents
    n_actions = []
    for agent in agents:
        space = env.action_space(agent)
        assert isinstance(space, Discrete), "sumo-rl's signals choose among their green phases"
        n_actions.append(int(space.n))
    data: dict[str, list[np.ndarray]] = {"obs": [], "actions": [], "rewards": []}
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        while env.agents:
            actions = {a: int(rng.integers(n)) for a, n in zip(agents, n_actions, strict=True)}
            stacked = np.stack([obs[a] for a in agents])
            obs, rewards, _, _, _ = env.step(actions)
            rows.append((stacked, np.array([actions[a] for a in agents]), np.array([rewards[a] for a in agents])))
        for key, part in zip(data, zip(*rows, strict=True), strict=True):
            data[key].append(np.array(part))
    env.close()
    data["n_actions"] = [np.array(n_actions)]
    return data


def one_hot(actions: np.ndarray, n: int) -> np.ndarray:
    return np.eye(n)[actions].reshape(*actions.shape[:-1], -1)


def ridge_r2(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray) -> float:
    """:return: held-out R² of a ridge regression (λ = 1, inputs standardised on the training part)"""
    mean, std = x_train.mean(0), x_train.std(0) + 1e-8
    a, b = (x_train - mean) / std, (x_test - mean) / std
    a, b = np.c_[a, np.ones(len(a))], np.c_[b, np.ones(len(b))]
    w = np.linalg.solve(a.T @ a + np.eye(a.shape[1]), a.T @ y_train)
    return float(1.0 - np.mean((b @ w - y_test) ** 2) / np.var(y_test))


def mlp_r2(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray, seed: int) -> float:
    """:return: held-out R² of a (64, 64) tanh MLP fitted with Adam for 300 full-batch steps, inputs standardised"""
    th.manual_seed(seed)
    mean, std = x_train.mean(0), x_train.std(0) + 1e-8
    xs = [th.as_tensor((x - mean) / std, dtype=th.float32) for x in (x_train, x_test)]
    scale = float(y_train.std()) + 1e-8
    target = th.as_tensor(y_train / scale, dtype=th.float32)
    net = th.nn.Sequential(
        th.nn.Linear(xs[0].shape[1], 64), th.nn.Tanh(), th.nn.Linear(64, 64), th.nn.Tanh(), th.nn.Linear(64, 1)
    )
    optimizer = th.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(300):
        optimizer.zero_grad()
        loss = ((net(xs[0]).squeeze(-1) - target) ** 2).mean()
        loss.backward()
        optimizer.step()
    with th.no_grad():
        pred = net(xs[1]).squeeze(-1).numpy() * scale
    return float(1.0 - np.mean((pred - y_test) ** 2) / np.var(y_test))


def scores(data: dict[str, list[np.ndarray]], seed: int) -> dict[str, Any]:
    """:return: the held-out R²s and ``r̄``'s statistics of one reward (the last episode held out)"""
    n_actions = int(data["n_actions"][0].max())
    obs = data["obs"]  # per episode (T, N, obs_dim)
    acts = [one_hot(a[..., None], n_actions) for a in data["actions"]]  # (T, N, n_actions)
    rewards = data["rewards"]  # (T, N)

    def split(parts: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        return np.concatenate(parts[:-1]), parts[-1]

    (o_tr, o_te), (a_tr, a_te), (r_tr, r_te) = split(obs), split(acts), split(rewards)
    joint_tr = np.c_[o_tr.reshape(len(o_tr), -1), a_tr.reshape(len(a_tr), -1)]
    joint_te = np.c_[o_te.reshape(len(o_te), -1), a_te.reshape(len(a_te), -1)]
    team_tr, team_te = r_tr.mean(1), r_te.mean(1)
    own = [(np.c_[o_tr[:, i], a_tr[:, i]], np.c_[o_te[:, i], a_te[:, i]], i) for i in range(o_tr.shape[1])]
    team = np.concatenate([r.mean(1) for r in rewards])
    return {
        "team_ridge": ridge_r2(joint_tr, team_tr, joint_te, team_te),
        "team_mlp": mlp_r2(joint_tr, team_tr, joint_te, team_te, seed),
        "own_ridge": float(np.median([ridge_r2(x, r_tr[:, i], y, r_te[:, i]) for x, y, i in own])),
        "own_mlp": float(np.median([mlp_r2(x, r_tr[:, i], y, r_te[:, i], seed) for x, y, i in own])),
        "team_lag1": float(np.mean([np.corrcoef(r.mean(1)[1:], r.mean(1)[:-1])[0, 1] for r in rewards])),
        "team_mean": float(team.mean()),
        "team_std": float(team.std()),
        "steps": int(sum(len(r) for r in rewards)),
    }


COLUMNS = {
    "team_ridge": "r̄ on (s, a), ridge",
    "team_mlp": "r̄ on (s, a), MLP",
    "own_ridge": "r^i on (o^i, a^i), ridge",
    "own_mlp": "r^i on (o^i, a^i), MLP",
}


def plot(results: dict[str, dict[str, Any]], net: str, path: str) -> None:
    fig, ax = plt.subplots(figsize=(9, 4.5))
    width = 0.8 / len(COLUMNS)
    x = np.arange(len(results))
    for k, (key, label) in enumerate(COLUMNS.items()):
        values = [max(results[fn][key], -0.25) for fn in results]  # clipped: below 0 all mean "no fit"
        ax.bar(x + (k - (len(COLUMNS) - 1) / 2) * width, values, width, label=label)
    ax.axhline(0, color="black", lw=0.8)
    ax.set_xticks(x, list(results))
    ax.set(ylabel="held-out R² (clipped at −0.25)", title=f"{net}: how much of each reward (s, a) explains")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--net", default="grid4x4", choices=["grid4x4", "arterial4x4"])
    parser.add_argument("--rewards", nargs="+", choices=REWARD_FNS, default=list(REWARD_FNS))
    parser.add_argument("--episodes", type=int, default=4, help="random-action episodes; the last is held out")
    parser.add_argument("--num-seconds", type=int, default=3600, help="simulated seconds per episode")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/traffic_reward_fit")
    args = parser.parse_args()
    if args.episodes < 2:
        parser.error("--episodes must be at least 2: one to fit on, the last held out")
    th.set_num_threads(1)
    cpu = time.process_time()
    results = {
        fn: scores(collect(args.net, fn, args.episodes, args.num_seconds, args.seed), args.seed) for fn in args.rewards
    }
    cpu = time.process_time() - cpu
    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, f"reward_fit_{args.net}")
    write_json(stem + ".json", {"args": vars(args), "code": code_version(), "cpu_seconds": cpu, "results": results})
    plot(results, args.net, stem + ".png")
    print(
        f"\n{args.net}, uniformly random actions, {args.episodes} episodes of {args.num_seconds} s, the last held out"
    )
    print(f"{'reward':<20}" + "".join(f"{label:>26}" for label in COLUMNS.values()) + f"{'lag-1 corr of r̄':>18}")
    for fn, row in results.items():
        print(f"{fn:<20}" + "".join(f"{row[key]:>26.3f}" for key in COLUMNS) + f"{row['team_lag1']:>18.3f}")
    print(f"\nCPU {cpu / 60:.1f} min; wrote {stem}.json and .png")


if __name__ == "__main__":
    main()
