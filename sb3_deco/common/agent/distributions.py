"""Action distributions for bounded ``Box`` actions.

A Gaussian whose samples are clipped to the box has a dead zone: once its mean leaves the box, every
executed action is the bound, ``Q(s, clip(a))`` stops depending on the sample, the Monte-Carlo counterfactual
advantage is zero and nothing pulls the mean back. The default for bounded boxes is therefore a
tanh-squashed Gaussian scaled to ``[low, high]``; a Beta distribution and the old clipped Gaussian are options
(``policy_kwargs={"action_distribution": "squashed" | "beta" | "clipped"}``).

Every distribution here separates two spaces:

- the *policy space*, where samples are stored in the rollout buffer and ``log_prob`` is evaluated: the
  pre-squash Gaussian sample ``u`` (squashed), the unit-interval sample ``x`` (Beta), or the raw Gaussian
  sample (clipped). Storing these keeps the log-probabilities of stored actions exact and finite, also for
  executed actions that round to a bound in float32;
- the *env space*, the executed action ``env_action(u)``, which the env, the critics and the reward estimators
  read.

``log_prob`` is the density of the executed action, ``log p_U(u) − log |d env_action / du|`` (the change of
variables; for the PPO ratio the Jacobian cancels, for the entropy it does not).
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import DiagGaussianDistribution, Distribution
from torch import nn
from torch.distributions import Beta
from torch.nn import functional as F

ACTION_DISTRIBUTIONS = ("squashed", "beta", "clipped")

#: Beta samples are kept this far inside ``(0, 1)``: float32 draws can be exactly 0 or 1, where the density of a
#: Beta with both concentrations above 1 is 0 (log-prob ``-inf``). Sampled and re-evaluated actions are the same
#: clamped value, so the stored log-probability stays exact.
BETA_EPS = 1e-6

SelfBounded = TypeVar("SelfBounded", bound="BoundedDistribution")


def check_box_widths(action_space: spaces.Box) -> None:
    """
    :raises ValueError: naming the dimensions where ``low == high``: an action fixed there has no density on a
        zero-width interval (``log(high − low) = −inf``, so log-probabilities are ``+inf`` and PPO ratios NaN)
    """
    fixed = np.argwhere(np.asarray(action_space.low) == np.asarray(action_space.high))
    if len(fixed):
        dims = [int(i[0]) for i in fixed] if fixed.shape[1] == 1 else [tuple(int(j) for j in i) for i in fixed]
        raise ValueError(
            f"the Box action space {action_space} has low == high in dimension(s) {dims}: an action that cannot "
            "vary has no probability density; drop those dimensions from the action space (an action wrapper can "
            "fill in their fixed value) or fix the bounds so that low < high"
        )


class BoundedDistribution(Distribution):
    """
    Base of the distributions on a bounded ``Box``: maps policy-space samples to executed actions.

    :param action_space: the bounded Box
    """

    #: Whether the distribution has a state-independent log standard deviation (a Gaussian's).
    has_log_std = True

    def __init__(self, action_space: spaces.Box):
        super().__init__()
        if not (np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
            raise ValueError(f"{type(self).__name__} needs a bounded Box, got {action_space}")
        check_box_widths(action_space)
        self.action_dim = int(np.prod(action_space.shape))
        self.low = th.as_tensor(action_space.low.reshape(-1), dtype=th.float32)
        self.high = th.as_tensor(action_space.high.reshape(-1), dtype=th.float32)

    def _bounds(self, like: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        return self.low.to(like), self.high.to(like)

    def env_action(self, actions: th.Tensor) -> th.Tensor:
        """:return: the executed actions (in ``[low, high]``) of policy-space ``actions``"""
        raise NotImplementedError

    def env_mode(self) -> th.Tensor:
        """:return: the deterministic executed action (``predict(deterministic=True)``)"""
        return self.env_action(self.mode())

    def actions_from_params(self, *args: th.Tensor, deterministic: bool = False) -> th.Tensor:  # type: ignore[override]
        self.proba_distribution(*args)
        return self.get_actions(deterministic=deterministic)

    def log_prob_from_params(self, *args: th.Tensor) -> tuple[th.Tensor, th.Tensor]:  # type: ignore[override]
        actions = self.actions_from_params(*args)
        return actions, self.log_prob(actions)


class _DiagGaussian(BoundedDistribution):
    """A diagonal Gaussian ``u ~ N(μ, σ²)`` with a state-independent ``log σ``, as SB3's; subclasses map ``u``."""

    distribution: th.distributions.Normal

    def proba_distribution_net(self, latent_dim: int, log_std_init: float = 0.0) -> tuple[nn.Module, nn.Parameter]:
        """:return: the mean layer and a state-independent log standard deviation, as SB3's Gaussian"""
        return DiagGaussianDistribution(self.action_dim).proba_distribution_net(latent_dim, log_std_init)

    def proba_distribution(  # type: ignore[override]
        self: SelfBounded, mean_actions: th.Tensor, log_std: th.Tensor
    ) -> SelfBounded:
        self.distribution = th.distributions.Normal(mean_actions, th.ones_like(mean_actions) * log_std.exp())
        return self

    def gaussian_log_prob(self, actions: th.Tensor) -> th.Tensor:
        """:return: ``log p_U(u)``, summed over the action's dimensions"""
        # Sums over the last dimension, as SB3's ``sum_independent_dims`` on ``(batch, dim)``, so that stacked
        # ``(agents, batch, dim)`` parameters work too.
        return self.distribution.log_prob(actions).sum(dim=-1)

    def sample(self) -> th.Tensor:
        return self.distribution.rsample()

    def mode(self) -> th.Tensor:
        return self.distribution.mean


class SquashedGaussianDistribution(_DiagGaussian):
    """
    ``a = low + (tanh(u) + 1) (high − low) / 2`` with ``u ~ N(μ, σ²)`` diagonal (as SAC's squashed Gaussian,
    here for an on-policy learner). Stored actions are ``u``.

    :param action_space: the bounded Box
    """

    def log_abs_det_jacobian(self, u: th.Tensor) -> th.Tensor:
        """:return: ``Σ_k log |d a_k / d u_k|``, with ``log(1 − tanh²u) = 2 (log 2 − u − softplus(−2u))`` (stable)"""
        low, high = self._bounds(u)
        log_scale = th.log((high - low) / 2)
        return (log_scale + 2 * (np.log(2.0) - u - F.softplus(-2 * u))).sum(dim=-1)

    def log_prob(self, actions: th.Tensor) -> th.Tensor:
        return self.gaussian_log_prob(actions) - self.log_abs_det_jacobian(actions)

    def entropy(self, noise: th.Tensor | None = None) -> th.Tensor:
        """
        ``H(a) = H(u) + E[log |da/du|]``; the expectation has no closed form: one reparameterised draw.

        :param noise: standard-normal noise for the draw, ``u = μ + noise σ`` (as ``rsample`` draws it); None draws it
        """
        gaussian = self.distribution.entropy().sum(dim=-1)
        if noise is None:
            u = self.distribution.rsample()
        else:
            u = self.distribution.loc + noise * self.distribution.scale
        return gaussian + self.log_abs_det_jacobian(u)

    def env_action(self, actions: th.Tensor) -> th.Tensor:
        low, high = self._bounds(actions)
        return low + (th.tanh(actions) + 1) * (high - low) / 2

    def policy_action(self, env_actions: th.Tensor) -> th.Tensor:
        """:return: ``u`` of executed actions strictly inside the box (the inverse of :meth:`env_action`)"""
        low, high = self._bounds(env_actions)
        return th.atanh(2 * (env_actions - low) / (high - low) - 1)


class BetaDistribution(BoundedDistribution):
    """
    ``a = low + x (high − low)`` with ``x ~ Beta(α, β)`` per dimension, ``α, β = 1 + softplus(·)`` so that the
    density is unimodal and its mode defined (Chou et al., ICML 2017). Stored actions are ``x``, kept
    :data:`BETA_EPS` inside ``(0, 1)``.

    :param action_space: the bounded Box
    """

    distribution: Beta

    has_log_std = False

    def proba_distribution_net(self, latent_dim: int) -> nn.Module:  # type: ignore[override]
        """:return: one layer giving both concentrations' pre-activations"""
        return nn.Linear(latent_dim, 2 * self.action_dim)

    def proba_distribution(self: SelfBounded, params: th.Tensor) -> SelfBounded:  # type: ignore[override]
        alpha, beta = (1.0 + F.softplus(part) for part in th.chunk(params, 2, dim=-1))
        self.distribution = Beta(alpha, beta)
        return self

    def _log_scale(self, like: th.Tensor) -> th.Tensor:
        low, high = self._bounds(like)
        return th.log(high - low).sum()

    def log_prob(self, actions: th.Tensor) -> th.Tensor:
        x = actions.clamp(BETA_EPS, 1 - BETA_EPS)
        return self.distribution.log_prob(x).sum(dim=-1) - self._log_scale(actions)

    def entropy(self) -> th.Tensor:
        return self.distribution.entropy().sum(dim=-1) + self._log_scale(self.distribution.concentration1)

    def sample(self) -> th.Tensor:
        return self.distribution.rsample().clamp(BETA_EPS, 1 - BETA_EPS)

    def mode(self) -> th.Tensor:
        alpha, beta = self.distribution.concentration1, self.distribution.concentration0
        total = alpha + beta - 2
        # α = β = 1 (flat density) has no mode: take the centre.
        return th.where(total > 1e-6, (alpha - 1) / total.clamp_min(1e-6), th.full_like(alpha, 0.5))

    def env_action(self, actions: th.Tensor) -> th.Tensor:
        low, high = self._bounds(actions)
        return low + actions * (high - low)


class ClippedGaussianDistribution(_DiagGaussian):
    """
    SB3's default for Box actions: ``a = clip(u, low, high)``, ``u ~ N(μ, σ²)``. Kept as an option; it has the
    dead zone this module's docstring describes. ``log_prob`` is the Gaussian density of ``u``.

    :param action_space: the Box (unbounded dimensions are left as sampled)
    """

    def __init__(self, action_space: spaces.Box):
        Distribution.__init__(self)
        check_box_widths(action_space)
        self.action_dim = int(np.prod(action_space.shape))
        self.low = th.as_tensor(action_space.low.reshape(-1), dtype=th.float32)
        self.high = th.as_tensor(action_space.high.reshape(-1), dtype=th.float32)

    def log_prob(self, actions: th.Tensor) -> th.Tensor:
        return self.gaussian_log_prob(actions)

    def entropy(self) -> th.Tensor:
        return self.distribution.entropy().sum(dim=-1)

    def env_action(self, actions: th.Tensor) -> th.Tensor:
        low, high = self._bounds(actions)
        return th.max(th.min(actions, high), low)


def make_box_distribution(action_space: spaces.Box, kind: str | None) -> BoundedDistribution:
    """
    :param action_space: a Box action space
    :param kind: ``"squashed"``, ``"beta"``, ``"clipped"``, or None: squashed where every bound is finite,
        else clipped (a Gaussian on unbounded dimensions)
    :return: the distribution
    """
    bounded = bool(np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high)))
    if kind is None:
        kind = "squashed" if bounded else "clipped"
    if kind not in ACTION_DISTRIBUTIONS:
        raise ValueError(f"action_distribution must be one of {ACTION_DISTRIBUTIONS} (or None), got {kind!r}")
    if kind != "clipped" and not bounded:
        raise ValueError(f"action_distribution={kind!r} needs finite Box bounds, got {action_space}")
    classes: dict[str, type[BoundedDistribution]] = {
        "squashed": SquashedGaussianDistribution,
        "beta": BetaDistribution,
        "clipped": ClippedGaussianDistribution,
    }
    return classes[kind](action_space)
