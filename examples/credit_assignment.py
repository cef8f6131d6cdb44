"""Eq. 5 where its effect is known: the counterfactual advantage against the return on the credit bed.

On :class:`sb3_deco_envs.credit_bed.CreditBed` the truncated counterfactual advantage of Eq. 5 is known in closed
form, so Q-Deco's actor can follow three advantages on the same team:

- ``exact``: Eq. 5 with the exact ``Q̃^i`` (:meth:`CreditBed.own_terms`; the other agents' terms cancel);
- ``critic``: Eq. 5 with the learned critic, ``Q̂^i(s, a^i) − Σ_b π^i(b | s^i) Q̂^i(s, b)`` (``q_advantage="critic"``);
- ``critic_team``: the same with the critic trained on the true ``r̄`` instead of the consensus estimate ``r̂``,
  which tells the critic's share of the gap from the estimator's;
- ``return``: the critic's TD(λ) target in place of ``Q̂^i(s, a^i)`` (``q_advantage="return"``), which keeps the
  other agents' reward terms;
- ``return_exact`` (bandits only): the return with the exact baseline, ``r̄ − E[r̄ | s]``, which on the noise-free
  bed is the sum of every agent's exact Eq. 5 advantage: what the return costs when nothing is learned.

For every agent count N the script trains one Q-Deco team per advantage and seed, and records

- the per-sample policy-gradient noise of each advantage on the same rollouts (every team computes them all at
  every rollout end, for agent 0's actor parameters): ``tr Cov(∇ log π · A) / (E[∇ log π · A] · u)²``, the noise
  over the squared signal along the true gradient's direction ``u`` (exact for Discrete actions, the exact
  advantage's mean gradient for Box), about the samples a gradient estimate needs for a relative error of 1; no
  rescaling of ``A`` (advantage normalisation) changes it. It is reported for the exact advantage, and for the
  others as a multiple of the exact one's on the same rollout;
- the correlation of the learned critic's advantage with the exact one;
- the normalised score ``(J − J_random) / (J* − J_random)`` of the stochastic policies, exact (Box: a Monte-Carlo
  mean over draws), after every rollout, and the joint steps to the first score of 0.9.

::

    python examples/credit_assignment.py --agents 2 4 8 16 32 --seeds 0 1 2 --budget 40000 --out results/credit
    python examples/credit_assignment.py --agents 2 4 --seeds 0 --budget 2048 --out /tmp/credit   # a smoke run

Writes ``credit_<action>_<coupling>_h<horizon>.json`` and ``.png`` to ``--out`` (with ``_r<rounds>``,
``_<architecture>``, ``_cep<k>``, ``_obs``, ``_w<steps>``, ``_g<γ>``, ``_avg``, ``_k<κ>``, ``_terms`` or ``_e<hash>``
when ``--rounds``, ``--critic-architecture``, ``--critic-epochs``, ``--critic-input``, ``--actor-warmup``, ``--gamma``,
``--objective``, ``--estimator-kappa``, ``--estimator-form`` or ``--estimator`` are set), and prints the table. A
run already in that file (same N, seed and mode) is not run again. Each run's record holds its settings, seed, code
version (the git commit), score curve (the bed's score is exact: no episodes are sampled), gradient statistics after
every rollout, and CPU time.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import time
from typing import Any

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import networkx as nx  # noqa: E402
import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from gymnasium import spaces  # noqa: E402
from study_records import write_json  # noqa: E402
from tune_spread import code_version  # noqa: E402

from sb3_deco import DecoTeam, QDeco, VDeco  # noqa: E402
from sb3_deco.common.team.callback import TeamCallback  # noqa: E402
from sb3_deco.common.utils import flat_dim, flatten_batch  # noqa: E402
from sb3_deco_envs.credit_bed import CreditBed  # noqa: E402

MODES = ("exact", "critic", "critic_team", "return", "return_exact", "vdeco")
#: The library's defaults but for a shorter rollout (a bandit's episodes are one step).
PRESET: dict[str, Any] = dict(n_steps=64, batch_size=256, n_epochs=4)
BOX_DRAWS = 64  # Monte-Carlo draws per state for Box baselines and scores
EARLY = 5120  # joint steps: the first ten rollouts, where the exact advantage's noise is quoted


class BedQDeco(QDeco):
    """Q-Deco whose actor follows ``mode``'s advantage; it computes the others too, and their gradient statistics."""

    bed: CreditBed
    index: int
    mode: str = "critic"
    #: Joint steps whose rollouts leave the actor still: its advantages are zeroed, the critic still learns.
    actor_warmup: int = 0
    own_r2: float | None = None
    statistics: list[dict[str, float]]
    team_models: list[BedQDeco]

    def finish_rollout(self) -> None:
        buf = self.rollout_buffer
        found = {}
        if self.q_advantage == "estimate":  # its critic learns only what follows the step: one advantage
            super().finish_rollout()
            found["critic"] = buf.advantages.copy()
        else:
            for source in ("critic", "return"):
                self.q_advantage = source
                super().finish_rollout()
                found[source] = buf.advantages.copy()
        if self.reward_source == "team":  # this team's critic learns from r̄ itself
            found = {"critic_team": found["critic"]}
        states = buf.flat("states").reshape(-1, self.bed.n_agents, self.bed.n_states).argmax(axis=2)
        obs, actions = buf.flat("observations").reshape(-1), buf.flat("actions")
        shape = (self.n_steps, self.n_envs)
        found["exact"] = self.exact_advantages(states, obs, actions).reshape(shape)
        if self.bed.horizon == 1 and (self.index == 0 or self.mode == "return_exact"):
            # r̄ − E[r̄ | s] = Σ_j Ã^j(s, a^j) on the noise-free bed (every reward term belongs to one agent's action).
            found["return_exact"] = sum(
                m.exact_advantages(states, m.rollout_buffer.flat("observations").reshape(-1),
                                   m.rollout_buffer.flat("actions"))
                for m in self.team_models
            ).reshape(shape)  # fmt: skip
        buf.advantages = found[self.mode].astype(np.float32)
        if self.num_timesteps <= self.actor_warmup:
            buf.advantages[:] = 0.0  # only the entropy bonus moves the actor: the critic learns before it is used
        if self.index == 0:
            self.statistics.append(gradient_statistics(self, obs, actions, found))
        if self.reward_source == "estimate":
            self.own_r2 = own_direction_r2(self, self.bed, self.index)

    def exact_advantages(self, states: np.ndarray, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """:return: ``(n,)`` Eq. 5's advantage with the exact ``Q̃^i`` (the other agents' terms cancel)"""
        return own_effects(self, self.index, lambda b: self.bed.own_terms(self.index, states, b), obs, actions)


def own_effects(model: Any, index: int, value: Any, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """
    ``value(a^i) − E_{b ~ π^i}[value(b)]`` on the rollout's samples, divided by N: with the bed's own terms for
    ``value``, agent ``index``'s exact own-action effect on ``r̄``, ``E[r̄ | s, a^i] − E[r̄ | s]`` (Eq. 5's exact
    advantage); with the agent's estimate ``N · r̂^i``, the same effect as its estimate sees it.

    :param value: ``(n,)`` executed actions of agent ``index`` (Discrete: indices) -> ``(n,)`` values
    :return: ``(n,)`` the effects, at the current policy
    """
    n_agents = len(model.joint_action_spaces)
    with th.no_grad():
        distribution = model.policy.get_distribution(model.policy.obs_to_tensor(obs)[0])
        if isinstance(model.action_space, spaces.Discrete):
            k = int(model.action_space.n)
            g = np.stack([value(np.full(len(obs), b)) for b in range(k)], 1)
            probs = distribution.distribution.probs.cpu().numpy()
            taken = g[np.arange(len(obs)), actions.reshape(-1).astype(np.int64)]
            return (taken - (probs * g).sum(axis=1)) / n_agents
        taken = value(model.executed_actions(actions))
        draws = [model.policy.env_action(distribution.sample()).cpu().numpy() for _ in range(BOX_DRAWS)]
        baseline = np.mean([value(d) for d in draws], axis=0)
        return (taken - baseline) / n_agents


def own_direction_r2(model: Any, bed: CreditBed, index: int) -> float:
    """
    :return: the share of the variance of agent ``index``'s exact own-action effect on ``r̄`` that its estimate
        ``r̂^i`` explains, ``1 − E[(d̂ − d)²] / Var(d)``, on its last rollout and at the current policy (the other
        agents' actions as they were drawn)
    """
    buf = model.rollout_buffer
    states_in, joint = buf.flat("states"), buf.flat("joint_actions")
    local = states_in.reshape(-1, bed.n_agents, bed.n_states).argmax(axis=2)
    obs, actions = buf.flat("observations").reshape(-1), buf.flat("actions")
    spaces_ = model.joint_action_spaces
    start = sum(flat_dim(sp) for sp in spaces_[:index])
    columns = slice(start, start + flat_dim(spaces_[index]))

    def estimate(b: np.ndarray) -> np.ndarray:
        substituted = joint.copy()
        substituted[:, columns] = flatten_batch(spaces_[index], b)
        return bed.n_agents * model._estimate_team_reward(states_in, substituted)

    truth = own_effects(model, index, lambda b: bed.own_terms(index, local, b), obs, actions)
    seen = own_effects(model, index, estimate, obs, actions)
    variance = float(np.var(truth))
    return 1.0 - float(np.mean((seen - truth) ** 2)) / variance if variance > 0 else float("nan")


class BedVDeco(VDeco):
    """V-Deco as the library trains it, which records its estimate's own-direction R² after every rollout."""

    bed: CreditBed
    index: int
    own_r2: float | None = None

    def finish_rollout_with(self, r_hat: np.ndarray) -> None:
        super().finish_rollout_with(r_hat)
        self.own_r2 = own_direction_r2(self, self.bed, self.index)


class BedQDecoOnTeamReward(BedQDeco):
    """:class:`BedQDeco` whose critic learns from the team reward ``r̄`` (as the Central baselines' do)."""

    reward_source = "team"


def per_sample_scores(model: QDeco, obs: np.ndarray, actions: np.ndarray) -> th.Tensor:
    """:return: ``(n, P)`` the gradients of ``log π(a_k | o_k)`` in the actor's parameters"""
    params = [p for p in model.policy.actor_parameters() if p.requires_grad]
    rows = []
    for k in range(len(obs)):
        o = model.policy.obs_to_tensor(obs[k : k + 1])[0]
        a = th.as_tensor(np.asarray(actions[k : k + 1]), dtype=th.float32)
        log_prob, _ = model.policy.evaluate_actions(o, a)
        grads = th.autograd.grad(log_prob.sum(), params, allow_unused=True)
        flat = [(g if g is not None else th.zeros_like(p)).reshape(-1) for g, p in zip(grads, params, strict=True)]
        rows.append(th.cat(flat))
    return th.stack(rows).double()


def true_gradient(model: BedQDeco) -> th.Tensor:
    """:return: ``∇_θ J`` of agent i's actor, exact for Discrete actions (a sum over its states and actions)"""
    bed, n_actions = model.bed, int(model.action_space.n)  # type: ignore[attr-defined]
    obs = np.repeat(np.arange(bed.n_states), n_actions)
    actions = np.tile(np.arange(n_actions), bed.n_states)
    scores = per_sample_scores(model, obs, actions)
    with th.no_grad():
        probs = model.policy.action_probabilities(model.policy.obs_to_tensor(np.arange(bed.n_states))[0]).numpy()
    index = np.full(n_actions, model.index)
    weights = []
    for s in range(bed.n_states):
        g = bed._term("own", index, np.full(n_actions, s), np.arange(n_actions))
        g = g + bed.expected_neighbour_term(model.index, np.arange(n_actions))
        weights.append(bed.stationary[model.index, s] * probs[s] * (g - probs[s] @ g) / bed.n_agents)
    return (scores * th.as_tensor(np.concatenate(weights))[:, None]).sum(dim=0)


def gradient_statistics(
    model: BedQDeco, obs: np.ndarray, actions: np.ndarray, advantages: dict[str, np.ndarray]
) -> dict[str, float]:
    """
    :return: per advantage, the per-sample noise over the signal along the true gradient ``u = ∇J / |∇J|``,
        ``tr Cov(score · A) / (E[score · A] · u)²`` (infinite where the signal is not above its noise), which no
        rescaling of ``A`` changes; the learned critic's correlation with the exact advantage
    """
    rng = np.random.default_rng(len(model.statistics))
    discrete = isinstance(model.action_space, spaces.Discrete)
    rows = rng.permutation(len(obs))[: len(obs) if discrete else 256]
    if discrete:  # only S x A distinct scores
        n_actions = int(model.action_space.n)  # type: ignore[attr-defined]
        pairs = obs[rows].astype(np.int64) * n_actions + actions.reshape(-1)[rows].astype(np.int64)
        table = per_sample_scores(model, np.repeat(np.arange(model.bed.n_states), n_actions),
                                  np.tile(np.arange(n_actions), model.bed.n_states))  # fmt: skip
        scores = table[th.as_tensor(pairs)]
    else:
        scores = per_sample_scores(model, obs[rows], actions[rows])
    flat = {mode: th.as_tensor(a.reshape(-1)[rows], dtype=th.float64) for mode, a in advantages.items()}
    truth = true_gradient(model) if discrete else (scores * flat["exact"][:, None]).mean(dim=0)
    u = truth / truth.norm().clamp_min(1e-30)
    out: dict[str, float] = {"timesteps": float(model.num_timesteps)}
    for mode, adv in flat.items():
        g = scores * adv[:, None]
        noise = float(((g - g.mean(dim=0)) ** 2).sum(dim=1).mean())
        along = g @ u  # the signal's square, less the sample mean's own noise (unbiased)
        signal = float(along.mean()) ** 2 - float(along.var()) / len(along)
        out[f"relvar_{mode}"] = noise / signal if signal > 0 else float("inf")
    for mode in ("critic", "critic_team"):
        if mode in flat:
            out[f"corr_{mode}"] = float(np.corrcoef(flat[mode].numpy(), flat["exact"].numpy())[0, 1])
    return out


class ScoreCallback(TeamCallback):
    """The normalised exact score of the team's stochastic policies after every rollout."""

    def __init__(self, bed: CreditBed):
        super().__init__()
        self.bed = bed
        self.best, self.random = bed.best_team_reward(), bed.random_team_reward()
        self.curve: list[tuple[int, float]] = []
        #: (joint steps, median over the agents of the estimate's own-direction R²), after every rollout
        self.own_r2: list[tuple[int, float]] = []

    def _on_update(self) -> bool:
        self.curve.append((self.num_timesteps, score(self.team, self.bed, self.best, self.random)))
        r2 = [m.own_r2 for m in self.team.models.values() if getattr(m, "own_r2", None) is not None]
        if r2:
            self.own_r2.append((self.num_timesteps, float(np.median(r2))))
            self.team.logger.record("deco/own_direction_r2", self.own_r2[-1][1])
        return True


def score(team: DecoTeam, bed: CreditBed, best: float, random: float) -> float:
    """:return: ``(J − J_random) / (J* − J_random)`` of the team's stochastic policies"""
    models = list(team.models.values())
    states = np.arange(bed.n_states)
    with th.no_grad():
        if bed.action_type == "discrete":
            probs = [m.policy.action_probabilities(m.policy.obs_to_tensor(states)[0]).numpy() for m in models]
            value = bed.expected_team_reward(lambda i, s, _: probs[i][s])
        else:
            draws = [m.predict(np.repeat(states, BOX_DRAWS), deterministic=False)[0].reshape(bed.n_states, -1)
                     for m in models]  # fmt: skip
            value = bed.expected_team_reward(lambda i, s: draws[i][s])
    return (value - random) / (best - random)


def run(
    bed_kwargs: dict[str, Any], mode: str, seed: int, budget: int, n_envs: int, rounds: int, options: dict[str, Any]
) -> dict[str, Any]:
    """
    Train one team.

    :param options: ``critic_architecture``, ``critic_epochs`` and ``estimator_kappa`` (None: all actions)
    :return: its score curve, gradient statistics and CPU time
    """
    bed = CreditBed(**bed_kwargs)
    algo: Any = {"critic_team": BedQDecoOnTeamReward, "vdeco": BedVDeco}.get(mode, BedQDeco)
    policy_kwargs = {"critic_architecture": options["critic_architecture"]} if mode != "vdeco" else None
    team = DecoTeam(algo, lambda: CreditBed(**bed_kwargs), nx.cycle_graph(bed.n_agents), n_envs=n_envs,
                    seed=seed, consensus={"rounds": rounds}, config={"estimator_kappa": options["estimator_kappa"]},
                    estimator={"form": options["estimator_form"], **options["estimator"]},
                    critic_epochs=options["critic_epochs"], critic_input=options.get("critic_input", "state"),
                    policy_kwargs=policy_kwargs, **{k: options[k] for k in ("gamma", "objective") if k in options},
                    **({"q_advantage": options["q_advantage"]} if mode == "critic" and "q_advantage" in options
                       else {}),
                    **PRESET)  # fmt: skip
    for i, model in enumerate(team.models.values()):
        model.bed, model.index, model.mode, model.statistics = bed, i, mode, []
        model.team_models = list(team.models.values())
        model.actor_warmup = options.get("actor_warmup", 0)
    callback = ScoreCallback(bed)
    start = time.process_time()
    team.learn(budget, callback=[callback])
    steps = [t for t, s in callback.curve if s >= 0.9]
    r2 = team.estimator_r2(n_steps=1024, seed=seed)  # how well R(s, a; λ^i) knows r̄ at the end
    return {
        "mode": mode, "seed": seed, "n_agents": bed.n_agents, "budget": budget, "curve": callback.curve,
        "steps_to_90": steps[0] if steps else None, "final_score": callback.curve[-1][1],
        "statistics": team.models["agent_0"].statistics, "cpu_s": time.process_time() - start,
        "estimator_r2": float(np.median(list(r2.values()))), "own_r2_curve": callback.own_r2,
        "own_r2": callback.own_r2[-1][1] if callback.own_r2 else None,
    }  # fmt: skip


def summarise(runs: list[dict[str, Any]], budget: int) -> list[dict[str, Any]]:
    """
    :return: one row per N: the exact advantage's gradient noise (median over the rollouts of the first
        ``EARLY`` joint steps, while the gradient is large), every advantage's noise as a multiple of the exact
        one's on the same rollout (median over all teams and rollouts, and over those of the first ``EARLY`` joint
        steps), and per trained advantage the median joint
        steps to a score of 0.9 (a run that never got there counts as the budget, so the median is then a lower
        bound) and the final score, mean ± SE over seeds
    """
    rows = []
    for n in sorted({r["n_agents"] for r in runs}):
        mine = [r for r in runs if r["n_agents"] == n]
        stats = [s for r in mine for s in r["statistics"]]
        row: dict[str, Any] = {"n_agents": n}
        for mode in ("critic", "critic_team"):
            # A critic that starts flat in the own action (decomposed, compatible) gives all-zero advantages at
            # first, which correlate with nothing: those rollouts have no correlation to count.
            corr = [s[f"corr_{mode}"] for s in stats if np.isfinite(s.get(f"corr_{mode}", np.nan))]
            row[f"corr_{mode}"] = float(np.median(corr)) if corr else float("nan")
        r2 = [r["estimator_r2"] for r in mine if r.get("estimator_r2") is not None]
        row["estimator_r2"] = float(np.median(r2)) if r2 else float("nan")
        for mode in ("critic", "vdeco"):  # the estimate's own-direction R² at the end, median over runs
            own = [r["own_r2"] for r in mine if r["mode"] == mode and r.get("own_r2") is not None]
            row[f"own_r2_{mode}"] = float(np.median(own)) if own else float("nan")
        early = [s["relvar_exact"] for s in stats if s["timesteps"] <= EARLY]
        row["relvar_exact"] = float(np.median(early)) if early else float("nan")
        for mode in MODES:
            for key, limit in ((f"ratio_{mode}", np.inf), (f"early_{mode}", EARLY)):
                usable = [s for s in stats if np.isfinite(s["relvar_exact"]) and s["timesteps"] <= limit]
                ratios = [s[f"relvar_{mode}"] / s["relvar_exact"] for s in usable if f"relvar_{mode}" in s]
                row[key] = float(np.median(ratios)) if ratios else None
            trained = [r for r in mine if r["mode"] == mode]
            if not trained:
                continue
            reached = [r["steps_to_90"] for r in trained]
            finals = np.array([r["final_score"] for r in trained])
            row[f"steps_{mode}"] = float(np.median([r.get("budget", budget) if r["steps_to_90"] is None
                                                    else r["steps_to_90"] for r in trained]))  # fmt: skip
            row[f"reached_{mode}"] = f"{sum(t is not None for t in reached)}/{len(reached)}"
            row[f"final_{mode}"] = [float(finals.mean()), float(finals.std(ddof=1) / np.sqrt(len(finals)))
                                    if len(finals) > 1 else float("nan")]  # fmt: skip
        rows.append(row)
    return rows


def print_table(rows: list[dict[str, Any]], title: str) -> None:
    print(f"\n{title}")
    print("per-sample gradient noise over squared signal, tr Cov / (E[g].u)^2: the exact advantage's (early), and")
    print("each advantage's as a multiple of the exact one's on the same rollouts (median over teams and rollouts)")
    others = MODES[1:]
    print(f"{'N':>3}{'exact':>10} " + "".join(f"{'x ' + m:>15}" for m in others) + "  corr(critic | critic_team)  R2")
    for r in rows:
        cells = "".join(f"{r[f'ratio_{m}']:>15.3g}" if r[f"ratio_{m}"] is not None else f"{'-':>15}" for m in others)
        corr = f"{r['corr_critic']:>9.2f} | {r['corr_critic_team']:<9.2f}"
        print(f"{r['n_agents']:>3}{r['relvar_exact']:>10.3g} {cells}  {corr}{r['estimator_r2']:>11.3f}")
    print("the estimate's own-direction R² at the end (median over runs): Q-Deco (critic) | V-Deco")
    for r in rows:
        print(f"{r['n_agents']:>3}  {r['own_r2_critic']:>8.3f} | {r['own_r2_vdeco']:<8.3f}")
    print(f"the same multiples over the first {EARLY} joint steps only")
    for r in rows:
        cells = "".join(f"{r[f'early_{m}']:>15.3g}" if r[f"early_{m}"] is not None else f"{'-':>15}" for m in others)
        print(f"{r['n_agents']:>3}{'':>10} {cells}")
    print("joint steps to a score of 0.9 (median; runs that got there), final score mean ± SE")
    for r in rows:
        cells = [
            f"{m}: {r[f'steps_{m}']:.0f} ({r[f'reached_{m}']}), {r[f'final_{m}'][0]:.3f} ± {r[f'final_{m}'][1]:.3f}"
            for m in MODES
            if f"steps_{m}" in r
        ]
        print(f"{r['n_agents']:>3}  " + "; ".join(cells))


def plot(runs: list[dict[str, Any]], rows: list[dict[str, Any]], path: str, title: str) -> None:
    agents = [r["n_agents"] for r in rows]
    fig, axes = plt.subplots(1, 1 + len(agents), figsize=(4 * (1 + len(agents)), 3.4))
    for mode, colour in zip(MODES, ("C2", "C0", "C4", "C3", "C1", "C5"), strict=True):
        values = [np.nan if r[f"ratio_{mode}"] is None else r[f"ratio_{mode}"] for r in rows]
        axes[0].plot(agents, values, "o-", color=colour, label=mode)
        for ax, n in zip(axes[1:], agents, strict=True):
            for r in runs:
                if r["n_agents"] == n and r["mode"] == mode:
                    t, s = np.array(r["curve"]).T
                    ax.plot(t, s, color=colour, alpha=0.7, lw=1)
            ax.set_title(f"N = {n}")
            ax.axhline(0.9, color="grey", ls=":", lw=1)
            ax.set_xlabel("joint steps")
    axes[0].set(xscale="log", yscale="log", xlabel="agents N", ylabel="× exact Eq. 5's", title="gradient noise")
    axes[0].set_xticks(agents, [str(n) for n in agents])
    axes[0].xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    axes[0].legend()
    axes[1].set_ylabel("normalised score")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[2, 4, 8, 16, 32])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    parser.add_argument("--budget", type=int, default=40_000, help="joint env steps per run")
    parser.add_argument("--action-type", choices=["discrete", "box"], default="discrete")
    parser.add_argument("--coupling", choices=["own", "neighbour"], default="own")
    parser.add_argument("--horizon", type=int, default=1, help="1: the bandit")
    parser.add_argument("--n-envs", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=1, help="consensus rounds per rollout (the default: 1)")
    parser.add_argument("--critic-architecture", choices=["mlp", "decomposed", "compatible"], default="mlp")
    parser.add_argument("--critic-epochs", type=int, default=0, help="critic-only epochs per rollout")
    parser.add_argument("--critic-input", choices=["state", "obs"], default="state", help="what the critic reads")
    parser.add_argument("--actor-warmup", type=int, default=0,
                        help="joint steps whose rollouts train only the critic (zero actor advantages)")  # fmt: skip
    parser.add_argument("--gamma", type=float, default=0.99,
                        help="the learners' discount (suffix _g<gamma> unless the library's 0.99)")  # fmt: skip
    parser.add_argument("--objective", choices=["discounted", "average"], default="discounted",
                        help="the learners' objective (suffix _avg for the average reward)")  # fmt: skip
    parser.add_argument("--q-advantage", choices=["critic", "estimate"], default="critic",
                        help="the critic mode's Q̃^i: the critic's, or the estimate's step plus the critic's future "
                        "(suffix _qest)")  # fmt: skip
    parser.add_argument("--estimator-kappa", type=int, help="estimators read the actions within κ hops (default: all)")
    parser.add_argument("--estimator-form", choices=["joint", "terms"], default="joint",
                        help="the reward estimator: one joint network (the paper's) or per-agent terms")  # fmt: skip
    parser.add_argument("--estimator", type=json.loads, default={}, metavar="JSON",
                        help='more EstimatorConfig fields, e.g. \'{"epochs": 16}\' (suffix "_e<hash>")')  # fmt: skip
    parser.add_argument("--out", default="results/credit")
    args = parser.parse_args()
    options = {
        "critic_architecture": args.critic_architecture,
        "critic_epochs": args.critic_epochs,
        "estimator_kappa": args.estimator_kappa,
        "estimator_form": args.estimator_form,
        "estimator": args.estimator,
        "critic_input": args.critic_input,
        **({"actor_warmup": args.actor_warmup} if args.actor_warmup else {}),
        **({"gamma": args.gamma} if args.gamma != 0.99 else {}),
        **({"objective": args.objective} if args.objective != "discounted" else {}),
        **({"q_advantage": args.q_advantage} if args.q_advantage != "critic" else {}),
    }
    if args.horizon > 1 and "return_exact" in args.modes:
        args.modes.remove("return_exact")  # the exact return is written for bandits only
    th.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    name = (
        f"credit_{args.action_type}_{args.coupling}_h{args.horizon}"
        + (f"_r{args.rounds}" if args.rounds != 1 else "")
        + ("" if args.critic_architecture == "mlp" else f"_{args.critic_architecture}")
        + (f"_cep{args.critic_epochs}" if args.critic_epochs else "")
        + ("" if args.critic_input == "state" else f"_{args.critic_input}")
        + (f"_w{args.actor_warmup}" if args.actor_warmup else "")
        + (f"_g{args.gamma:g}" if args.gamma != 0.99 else "")
        + ("_avg" if args.objective == "average" else "")
        + ("_qest" if args.q_advantage == "estimate" else "")
        + ("" if args.estimator_kappa is None else f"_k{args.estimator_kappa}")
        + ("" if args.estimator_form == "joint" else f"_{args.estimator_form}")
        + (
            ""
            if not args.estimator
            else "_e" + hashlib.sha1(json.dumps(args.estimator, sort_keys=True).encode()).hexdigest()[:6]
        )
    )
    path = os.path.join(args.out, f"{name}.json")
    done: list[dict[str, Any]] = []
    if os.path.exists(path):
        with open(path) as f:
            done = json.load(f)["runs"]
    runs, code = list(done), code_version()
    bed = dict(action_type=args.action_type, coupling=args.coupling, horizon=args.horizon)
    common = {"budget": args.budget, "bed": bed, "n_envs": args.n_envs, "rounds": args.rounds, "preset": PRESET}
    for n in args.agents:
        bed_kwargs = dict(n_agents=n, **bed)
        for seed in args.seeds:
            for mode in args.modes:
                if any(r["n_agents"] == n and r["seed"] == seed and r["mode"] == mode for r in done):
                    continue
                record = run(bed_kwargs, mode, seed, args.budget, args.n_envs, args.rounds, options)
                record.update(settings={**common, "bed": bed_kwargs, **options}, code=code)
                runs.append(record)
                print(f"N={n} seed={seed} {mode}: final score {record['final_score']:.3f}, steps to 0.9 "
                      f"{record['steps_to_90']}, {record['cpu_s']:.0f} s CPU", flush=True)  # fmt: skip
                write_json(path, {"runs": runs, **common, **options}, indent=None)
    rows = summarise([r for r in runs if r["n_agents"] in args.agents], args.budget)
    title = f"credit bed: {args.action_type} actions, {args.coupling} terms, horizon {args.horizon}"
    print_table(rows, title)
    cpu = sum(r["cpu_s"] for r in runs)
    write_json(path, {"runs": runs, "rows": rows, "cpu_s": cpu, **common, **options}, indent=None)
    plot(runs, rows, os.path.join(args.out, f"{name}.png"), title)
    print(f"\nCPU time of all runs {cpu / 60:.1f} min; wrote {path} and {name}.png")


if __name__ == "__main__":
    main()
