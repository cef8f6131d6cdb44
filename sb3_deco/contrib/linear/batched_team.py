"""The paper's online linear experiment (Sec. 5.1), batched over agents: one tensor per quantity.

With ``n_steps=1`` the per-agent SB3 learners spend about 2 ms per agent per iteration in bookkeeping, too
slow for 10 agents over 100k iterations. :class:`BatchedLinearTeam` runs the same iteration as
``DecoTeam(algo_class, random_mdp_env, graph, n_steps=1, n_envs=1, policy=LinearFeaturePolicy, ...)``, for the
same algorithm classes (it reads their flags: critic kind, reward source, consensus parts), with every agent's
parameters stacked along a leading agent axis. It calls the same update maths
(:mod:`sb3_deco.common.agent.losses`, :func:`~sb3_deco.qdeco.qdeco.counterfactual_advantage`,
:func:`~sb3_deco.common.estimation.linear_features.feature_logits`) and the same :class:`ConsensusManager` draws.
``tests/test_batched_linear.py`` checks that both paths give the same parameters over 200 iterations.

The iteration, as in :meth:`DecoTeam.learn` with ``n_steps=1``:

1. every agent samples ``a^i ~ π^i(· | s)``; the env returns ``s'`` and the private rewards ``r^i``;
2. local fits: ``μ̃ = μ + α_μ (r^i − μ)`` and one SGD step of ``R(s, a; λ^i)`` on ``r^i``;
3. consensus rounds on the algorithm's parts (``λ, μ`` for Deco; the critic for Decentral);
4. targets and advantages from the mixed parameters, bootstrapped with the expected value under ``π(· | s')``;
5. the actor step ``θ ← θ + β Ã ∇ log π`` and the critic step ``ω ← ω + α (y − Q) ∇Q`` (plain SGD).

It supports the average-reward objective, ``clip_range=None``, ``ent_coef`` and no gradient clipping, which is
the paper's setting; the per-agent path matches it with ``max_grad_norm=inf``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import networkx as nx
import numpy as np
import torch as th

from sb3_deco.common.agent.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.agent.linear_policy import LinearFeaturePolicy
from sb3_deco.common.agent.losses import counterfactual_advantage, critic_loss, policy_gradient_loss
from sb3_deco.common.consensus.manager import ConsensusManager, RoundSchedule, mix_stacked
from sb3_deco.common.estimation.config import EstimatorConfig
from sb3_deco.common.estimation.linear_features import feature_logits
from sb3_deco.common.estimation.networks import ESTIMATOR_STEPS, squared_errors
from sb3_deco.common.schedules import StepDecay, Warmup, rate_at
from sb3_deco.common.utils import track_average

if TYPE_CHECKING:
    from sb3_deco_envs.random_mdp import RandomNetworkedMDP

#: ``sampler(probs, kind)``: draws one action per agent from ``(N, A)`` probabilities; ``kind`` is ``"act"`` for
#: the executed action and ``"bootstrap"`` for the joint critics' draw at ``s'``.
Sampler = Callable[[np.ndarray, str], np.ndarray]


def squared_error_rate(rate: float | StepDecay) -> float | StepDecay:
    """
    :return: the rate at which SGD on ``(r − w·φ)²`` takes the step ``w ← w + rate' (r − w·φ) φ`` of the paper's
        listing: half of ``rate``, since the squared error's gradient carries a factor 2
    """
    if isinstance(rate, StepDecay):
        return StepDecay(rate.scale / 2, rate.power, rate.offset)
    return rate / 2


def online_linear_kwargs(
    env: RandomNetworkedMDP,
    actor_rate: float | StepDecay,
    critic_rate: float | StepDecay,
    joint_features: np.ndarray | None = None,
    estimator_features: np.ndarray | None = None,
    own_estimator_features: np.ndarray | None = None,
    mu_source: str = "reward",
    actor_warmup_steps: int = 0,
    estimator_step: str = "sgd",
) -> dict[str, Any]:
    """
    The per-agent ``DecoTeam`` settings of the paper's online linear experiment: ``n_steps=1``, one epoch, plain
    SGD, no clipping, the average-reward objective, and :class:`LinearFeaturePolicy` with feature-table
    estimators. ``μ`` and ``λ`` take the critic's rate (Alg. 1, lines 7–8); the estimators' squared-error step
    carries a factor 2, so their rate is half of it.

    :param env: the random networked MDP (its feature tables)
    :param actor_rate: ``β_t``
    :param critic_rate: ``α_t``
    :param joint_features: ``(S, A^N, K)`` replaces the env's ``φ(s, a)`` table of the joint critics
    :param estimator_features: ``(S, A^N, K')`` the table of ``R(s, a; λ)`` (``joint_features`` by default)
    :param own_estimator_features: ``(N, S, A, L')`` the table of V-Deco's ``R(s, a^i; ζ)`` (the policy's
        ``f(s, a^i)`` by default, as the paper)
    :param mu_source: the study's option of what ``μ`` tracks (``EstimatorConfig.mu_source``)
    :param actor_warmup_steps: the study's actor warm-up: the actor's rate is 0 for this many steps
        (:class:`~sb3_deco.common.schedules.Warmup`)
    :param estimator_step: ``"sgd"`` or ``"nlms"``, the estimators' step (``EstimatorConfig.step``)
    :return: keyword arguments of ``DecoTeam(algo_class, env, graph, n_envs=1, **kwargs)``
    """
    phi = env.reward_features_flat if joint_features is None else np.asarray(joint_features)
    phi_estimator = phi if estimator_features is None else np.asarray(estimator_features)
    own = env.policy_features if own_estimator_features is None else np.asarray(own_estimator_features)
    return dict(
        policy=LinearFeaturePolicy,
        policy_kwargs=dict(policy_features=env.policy_features, state_features=env.state_features, joint_features=phi),
        n_steps=1,
        batch_size=1,
        n_epochs=1,
        objective="average",
        clip_range=None,
        normalize_advantage=False,
        # Eq. 5 as written (Q of the taken action from the critic), which the batched path implements.
        q_advantage="critic",
        ent_coef=0.0,
        vf_coef=0.5,
        max_grad_norm=float("inf"),
        learning_rate=Warmup(actor_rate, actor_warmup_steps) if actor_warmup_steps else actor_rate,
        critic_learning_rate=critic_rate,
        estimator=EstimatorConfig(
            learning_rate=squared_error_rate(critic_rate),
            mu_learning_rate=critic_rate,
            mu_source=mu_source,
            epochs=1,
            batch_size=1,
            buffer_size=0,
            max_grad_norm=None,  # plain SGD, as the listing (and the batched path)
            step=estimator_step,
            architecture="features",
            architecture_kwargs=dict(joint_features=phi_estimator, own_features=own),
        ),
    )


class BatchedLinearTeam:
    """
    All N agents of one Deco algorithm class on a :class:`~sb3_deco_envs.random_mdp.RandomNetworkedMDP`, online, with
    the linear models of :mod:`sb3_deco.common.estimation.linear_features` (all parameters start at zero).

    :param algo_class: QDeco, VDeco or one of the baselines
    :param env: the random networked MDP
    :param graph: the communication graph on ``0..N-1`` or on the agent names
    :param learning_rate: actor step size ``β_t`` (constant or :class:`StepDecay`)
    :param critic_learning_rate: critic step size ``α_t``
    :param estimator_learning_rate: step size of the squared-error fits of ``λ`` and ``ζ``
    :param mu_learning_rate: step size of ``μ``
    :param joint_features: ``(S, A^N, K)`` the table ``φ(s, a)`` of the joint critics (the env's
        ``reward_features_flat`` by default)
    :param estimator_features: ``(S, A^N, K')`` the table of ``R(s, a; λ)`` (``joint_features`` by default)
    :param own_estimator_features: ``(N, S, A, L')`` the table of ``R(s, a^i; ζ)`` (the policy's features by default)
    :param consensus_kwargs: passed to :class:`ConsensusManager` (``rounds``, ``fit_blocks``, ``edge_drop_prob``...)
    :param ent_coef: entropy bonus coefficient
    :param vf_coef: critic loss weight (0.5 gives the paper's critic step)
    :param mu_source: ``"reward"`` or ``"estimate"`` (``μ`` on ``r̂``), as the per-agent path's option
    :param actor_warmup_steps: the actor's rate is 0 for the first this many iterations, then ``β_{t − T0}``
    :param estimator_step: ``"sgd"`` or ``"nlms"`` (normalised LMS for ``λ`` and ``ζ``), as the per-agent option
    :param seed: seeds the env's trajectory, the consensus draws and the action sampler
    :param sampler: overrides the action sampler (tests replay another run's actions through it)
    """

    def __init__(
        self,
        algo_class: type[DecoOnPolicyAlgorithm],
        env: RandomNetworkedMDP,
        graph: nx.Graph,
        learning_rate: float | StepDecay,
        critic_learning_rate: float | StepDecay,
        estimator_learning_rate: float | StepDecay,
        mu_learning_rate: float | StepDecay,
        joint_features: np.ndarray | None = None,
        estimator_features: np.ndarray | None = None,
        own_estimator_features: np.ndarray | None = None,
        consensus_kwargs: dict | None = None,
        ent_coef: float = 0.0,
        vf_coef: float = 0.5,
        seed: int = 0,
        sampler: Sampler | None = None,
        mu_source: str = "reward",
        actor_warmup_steps: int = 0,
        estimator_step: str = "sgd",
    ):
        self.algo_class, self.env = algo_class, env
        self.n_agents, self.n_actions = env.n_agents, env.n_actions
        self.rates = {
            # The per-agent path's warm-up, the same schedule (0, then β_{t − T0}).
            "actor": Warmup(learning_rate, actor_warmup_steps) if actor_warmup_steps else learning_rate,
            "critic": critic_learning_rate,
            "estimator": estimator_learning_rate,
            "mu": mu_learning_rate,
        }
        self.ent_coef, self.vf_coef = ent_coef, vf_coef
        self.mu_source = mu_source
        if estimator_step not in ESTIMATOR_STEPS:
            raise ValueError(f"estimator_step must be one of {ESTIMATOR_STEPS}, got {estimator_step!r}")
        self.nlms = estimator_step == "nlms"
        self.agents = list(env.possible_agents)
        self.consensus = ConsensusManager(graph, self.agents, seed=seed, **(consensus_kwargs or {}))
        self._rng = np.random.default_rng(seed)
        self.sampler = sampler or self._sample

        f32 = th.float32
        self.policy_features = th.as_tensor(env.policy_features, dtype=f32)  # (N, S, A, L)
        self.state_features = th.as_tensor(env.state_features, dtype=f32)  # (S, D)
        phi = env.reward_features_flat if joint_features is None else joint_features
        self.joint_features = th.as_tensor(np.asarray(phi), dtype=f32)  # (S, A^N, K)
        phi_estimator = phi if estimator_features is None else estimator_features
        self.estimator_features = th.as_tensor(np.asarray(phi_estimator), dtype=f32)  # (S, A^N, K')
        n, a = self.n_agents, self.n_actions
        # Place value of each agent's action in the flat joint index (agent 0 most significant).
        self._place = th.as_tensor([a ** (n - 1 - i) for i in range(n)], dtype=th.long)

        kind, d = algo_class.critic_kind, self.state_features.shape[1]
        self.theta = th.zeros(n, self.policy_features.shape[-1], requires_grad=True)
        if kind == "q" and algo_class.joint_critic:
            shared = 1 if algo_class.shares_critic else n
            self.critic = th.zeros(shared, self.joint_features.shape[-1], requires_grad=True)
        elif kind == "q":
            self.critic = th.zeros(n, d, a, requires_grad=True)
        else:
            self.critic = th.zeros(1 if algo_class.shares_critic else n, d, requires_grad=True)
        k = self.estimator_features.shape[-1]
        self.lam = th.zeros(n, k, requires_grad=True) if algo_class.uses_reward_estimator else None
        uses_zeta = kind == "v" and getattr(algo_class, "uses_truncated_estimator", False)
        own = env.policy_features if own_estimator_features is None else own_estimator_features
        self.own_features = th.as_tensor(np.asarray(own), dtype=f32)  # (N, S, A, L')
        self.zeta = th.zeros(n, self.own_features.shape[-1], requires_grad=True) if uses_zeta else None
        self.mu = th.zeros(n)
        self.t = 0
        self.reward_sum = 0.0
        self.state = int(env.reset(seed=seed)[0][self.agents[0]])

    # ------------------------------------------------------------------ helpers
    def _sample(self, probs: np.ndarray, kind: str) -> np.ndarray:
        u = self._rng.random((len(probs), 1))
        return np.minimum((np.cumsum(probs, axis=1) < u).sum(axis=1), probs.shape[1] - 1)

    def _probs(self, state: int) -> th.Tensor:
        return th.softmax(feature_logits(self.policy_features[:, state], self.theta), dim=-1)

    def _counterfactual_index(self, actions: th.Tensor) -> th.Tensor:
        """``(N, A)``: agent i's row holds the flat joint index of ``(b, a^{-i})`` for every own action ``b``."""
        base = (actions * self._place).sum() - actions * self._place
        return base.unsqueeze(1) + th.arange(self.n_actions).unsqueeze(0) * self._place.unsqueeze(1)

    def _q_all(self, state: int, actions: th.Tensor | None) -> th.Tensor:
        """``(N, A)`` every agent's critic at ``state`` for each own action (joint critics need ``a^{-i}``)."""
        if self.algo_class.joint_critic:
            assert actions is not None
            phi = self.joint_features[state][self._counterfactual_index(actions)]  # (N, A, K)
            return (phi * self.critic.unsqueeze(1)).sum(-1)
        return th.einsum("d,nda->na", self.state_features[state], self.critic)

    def _values(self, state: int) -> th.Tensor:
        return (self.state_features[state] * self.critic).sum(-1).expand(self.n_agents)

    def _sgd(self, loss: th.Tensor, steps: list[tuple[th.Tensor, float]]) -> None:
        grads = th.autograd.grad(loss, [p for p, _ in steps], allow_unused=True)
        with th.no_grad():
            for (param, rate), grad in zip(steps, grads, strict=True):
                if grad is not None:
                    param -= rate * grad

    def _consensus_parts(self) -> list[th.Tensor]:
        parts = {"estimator": self.lam, "mu": self.mu.unsqueeze(1), "critic": self.critic.reshape(len(self.critic), -1)}
        return [parts[name] for name in self.algo_class.consensus_on]  # type: ignore[misc]

    def _mix(self) -> None:
        parts = self._consensus_parts()
        with th.no_grad():
            stacked = th.cat([p.detach() for p in parts], dim=1)
            consensus = self.consensus
            stacked = mix_stacked(stacked, consensus.weight_matrix(), consensus.aggregation, consensus.trim)
            offset = 0
            for name, part in zip(self.algo_class.consensus_on, parts, strict=True):
                chunk = stacked[:, offset : offset + part.shape[1]]
                offset += part.shape[1]
                if name == "mu":
                    self.mu = chunk[:, 0].clone()
                else:
                    target = self.lam if name == "estimator" else self.critic
                    assert target is not None
                    target.copy_(chunk.reshape(target.shape))

    # ------------------------------------------------------------------ the iteration
    def step(self) -> None:
        """One online iteration of every agent (the module docstring's steps 1–5)."""
        algo, n = self.algo_class, self.n_agents
        s = self.state
        log_probs = th.log_softmax(feature_logits(self.policy_features[:, s], self.theta), dim=-1)
        probs_s = log_probs.detach().exp()
        actions = th.as_tensor(self.sampler(probs_s.numpy().astype(np.float64), "act"), dtype=th.long)
        obs, rew, _, _, _ = self.env.step({agent: int(actions[i]) for i, agent in enumerate(self.agents)})
        rewards_64 = np.array([rew[agent] for agent in self.agents])
        rewards = th.as_tensor(rewards_64, dtype=th.float32)
        team = th.full((n,), float(np.float32(rewards_64.mean())))
        s_next = int(obs[self.agents[0]])
        self.t += 1
        self.reward_sum += float(rewards_64.mean())
        rate = {name: rate_at(r, self.t) for name, r in self.rates.items()}
        phi_sa = self.estimator_features[s, (actions * self._place).sum()]  # (K',)

        # 2–3. Local fits interleaved with the consensus rounds, as the team loop's end_rollout does them.
        schedule = RoundSchedule(self.consensus.rounds if algo.uses_consensus() else 0, self.consensus.fit_blocks)
        for r, fits, mixes in schedule:
            if r == 0:
                source = team if algo.reward_source == "team" else rewards
                if self.mu_source == "estimate" and self.lam is not None:
                    source = (self.lam @ phi_sa).detach()  # r̂ before this step's fit
                self.mu = th.as_tensor(track_average(self.mu, source, rate["mu"]))
            if fits and self.lam is not None:
                errors = squared_errors(self.lam @ phi_sa, rewards, phi_sa @ phi_sa if self.nlms else None)
                self._sgd(errors.sum(), [(self.lam, rate["estimator"])])
            if mixes:
                self._mix()

        # 4. The critic's reward and the bootstrap at s' (expected value under π(· | s')).
        with th.no_grad():
            if algo.reward_source == "team":
                critic_rewards = team
            elif algo.reward_source == "private":
                critic_rewards = rewards
            else:
                assert self.lam is not None
                critic_rewards = self.lam @ phi_sa
            probs_next = self._probs(s_next)
            if algo.critic_kind == "q":
                boot_actions = None
                if algo.joint_critic:
                    boot_actions = th.as_tensor(self.sampler(probs_next.numpy().astype(np.float64), "bootstrap"))
                next_values = (probs_next * self._q_all(s_next, boot_actions)).sum(-1)
            else:
                next_values = self._values(s_next)
            targets = critic_rewards - self.mu + next_values

        # 4–5. Advantages, then the actor and critic steps on the same losses as DecoOnPolicyAlgorithm.train.
        taken = log_probs.gather(1, actions.view(-1, 1)).squeeze(1)
        if algo.critic_kind == "q":
            q_all = self._q_all(s, actions)
            q_taken = q_all.gather(1, actions.view(-1, 1)).squeeze(1)
            advantages = counterfactual_advantage(q_all.detach(), probs_s, actions)
        else:
            values = self._values(s)
            q_taken = values
            actor_rewards = self._actor_rewards(s, actions, critic_rewards, phi_sa, rate)
            advantages = (actor_rewards - self.mu + next_values - values).detach()
        if algo.shares_critic:
            q_taken = q_taken[:1]  # only the owner (agent 0) trains a shared critic
            targets = targets[:1]
        entropy = -(log_probs.exp() * log_probs).sum(-1)
        loss = (
            policy_gradient_loss(taken, advantages).sum()
            - self.ent_coef * entropy.sum()
            + self.vf_coef * critic_loss(targets, q_taken).sum()
        )
        self._sgd(loss, [(self.theta, rate["actor"]), (self.critic, rate["critic"])])
        self.state = s_next

    def _actor_rewards(
        self, state: int, actions: th.Tensor, critic_rewards: th.Tensor, phi_sa: th.Tensor, rate: dict[str, float]
    ) -> th.Tensor:
        """A V actor's TD reward: ``R(s, a^i; ζ)`` (V-Deco, fitted here), ``R(s, a; λ)`` (V-Decentral), else ``r``."""
        if self.zeta is not None:
            own = self.own_features[th.arange(self.n_agents), state, actions]  # (N, L')
            norm = (own * own).sum(-1) if self.nlms else None
            errors = squared_errors((self.zeta * own).sum(-1), critic_rewards, norm)
            self._sgd(errors.sum(), [(self.zeta, rate["estimator"])])
            with th.no_grad():
                return (self.zeta * own).sum(-1)
        if self.lam is not None:
            with th.no_grad():
                return self.lam @ phi_sa
        return critic_rewards

    def learn(
        self, iterations: int, callback: Callable[[BatchedLinearTeam], None] | None = None, every: int = 0
    ) -> None:
        """
        Run ``iterations`` online iterations.

        :param callback: called with the team every ``every`` iterations (and after the last)
        :param every: the callback's period (0: only after the last)
        """
        for k in range(1, iterations + 1):
            self.step()
            if callback is not None and ((every and k % every == 0) or k == iterations):
                callback(self)

    # ------------------------------------------------------------------ read-outs
    @property
    def running_average_reward(self) -> float:
        """The globally averaged return so far, ``(1/t) Σ_τ r̄_τ`` (the paper's Fig. 1–2 curves)."""
        return self.reward_sum / max(self.t, 1)

    def policies(self) -> np.ndarray:
        """:return: ``(N, S, A)`` every agent's action probabilities, in float64, each row summing to 1"""
        with th.no_grad():
            logits = feature_logits(self.policy_features, self.theta.unsqueeze(1)).double()
        return th.softmax(logits, dim=-1).numpy()

    def critic_tables(self) -> np.ndarray:
        """
        :return: the learned values: ``(N, S, A)`` ``Q̃^i(s, b)``, ``(N, S, A^N)`` joint ``Q^i(s, a)`` (agent i's
            critic at the joint action), or ``(N, S)`` ``V^i(s)`` (a shared critic repeated)
        """
        with th.no_grad():
            if self.algo_class.critic_kind == "v":
                return (self.state_features @ self.critic.T).T.expand(self.n_agents, -1).double().numpy()
            if self.algo_class.joint_critic:
                tables = th.einsum("sjk,nk->nsj", self.joint_features, self.critic)
                return tables.expand(self.n_agents, -1, -1).double().numpy()
            return th.einsum("sd,nda->nsa", self.state_features, self.critic).double().numpy()

    def estimator_tables(self) -> np.ndarray | None:
        """:return: ``(N, S, A^N)`` every agent's ``R(s, a; λ^i)``, or None without an estimator"""
        if self.lam is None:
            return None
        with th.no_grad():
            return th.einsum("sjk,nk->nsj", self.estimator_features, self.lam).double().numpy()

    def parameters(self) -> dict[str, np.ndarray]:
        """:return: every stacked parameter as float64 numpy (``theta``, ``critic``, ``lambda``, ``zeta``, ``mu``)"""
        out = {"theta": self.theta, "critic": self.critic, "mu": self.mu, "lambda": self.lam, "zeta": self.zeta}
        return {k: v.detach().double().numpy().copy() for k, v in out.items() if v is not None}
