"""The settings of a Deco learner's reward estimators: :class:`EstimatorConfig`, and the flat keywords it replaces.

A learner takes ``estimator=EstimatorConfig(...)`` (or a dict of its fields). The same config builds the team-reward
estimator ``R(s, a; λ)`` and V-Deco's truncated ``R(s, a^i; ζ)``, two instances of
:class:`~sb3_deco.common.estimation.estimator.Estimator`. The former keywords (``estimator_learning_rate=``,
``estimator_kwargs=``, ``mu_learning_rate=``, ...) are still read, with one ``DeprecationWarning`` naming the new
spelling (:func:`resolve_estimator_config`).
"""

from __future__ import annotations

import dataclasses
import importlib
import warnings
from collections.abc import Mapping, Sequence
from numbers import Integral
from typing import Any

import torch as th
from torch import nn

from sb3_deco.common.estimation.networks import ESTIMATOR_STEPS
from sb3_deco.common.param_checks import check_int, check_number, check_rate
from sb3_deco.common.schedules import StepDecay

#: The networks an estimator can be (:data:`~sb3_deco.common.estimation.estimator.ARCHITECTURES` builds them).
ESTIMATOR_ARCHITECTURES = ("mlp", "pooled", "features")
#: The former flat keyword of each field (``estimator_kwargs`` is spread over several, see :data:`KWARGS_FIELDS`).
FLAT_KEYWORDS = {
    "estimator_learning_rate": "learning_rate",
    "estimator_epochs": "epochs",
    "estimator_batch_size": "batch_size",
    "estimator_buffer_size": "buffer_size",
    "estimator_max_grad_norm": "max_grad_norm",
    "estimator_step": "step",
    "mu_learning_rate": "mu_learning_rate",
    "mu_source": "mu_source",
    "estimator_seed": "seed",
    "estimator_neighbours": "neighbours",
}
#: What ``μ`` can track.
MU_SOURCES = ("reward", "estimate")
#: The shapes a team-reward estimator can take (:attr:`EstimatorConfig.form`).
ESTIMATOR_FORMS = ("joint", "terms")
#: The fit's settings that default by form. A joint estimator is averaged by consensus, whose fixed point is the fit
#: of ``r̄`` only while each rollout's local steps are few and plain (no optimiser moments to mix): SGD, small.
#: A term is fitted to the agent's own reward alone and is not averaged, so it may be fitted fast: on the credit
#: bed, Adam at 0.003 over 16 passes explains 98 % of each agent's own-action effect by 2,560 steps, where SGD at
#: 0.05 over 16 passes explains 38 %.
FORM_DEFAULTS: dict[str, dict[str, Any]] = {
    "joint": {"learning_rate": 0.05, "epochs": 4, "optimizer_class": th.optim.SGD},
    "terms": {"learning_rate": 0.003, "epochs": 16, "optimizer_class": th.optim.Adam},
}
#: The fields that hold classes.
CLASS_FIELDS = ("activation_fn", "optimizer_class")
#: The keys of the former ``estimator_kwargs`` that are fields; the others go to ``architecture_kwargs``.
KWARGS_FIELDS = ("net_arch", "activation_fn", "architecture", "optimizer_class", "optimizer_kwargs")
#: The keys of the former ``estimator_kwargs`` that are read by an architecture (into ``architecture_kwargs``).
ARCHITECTURE_KEYS = ("joint_features", "own_features")


@dataclasses.dataclass
class EstimatorConfig:
    """
    How a Deco learner builds and fits its reward estimators (the team's ``R(s, a; λ)`` and V-Deco's
    ``R(s, a^i; ζ)``) and the average-reward estimate ``μ``.

    :param learning_rate: step size of the local fit (constant or ``StepDecay``); the fit minimises the squared
        error, so an SGD step on ``λ`` is ``2 · rate · (r − R) ∇R``. None: the form's default (:data:`FORM_DEFAULTS`:
        0.05 for ``"joint"``, 0.003 for ``"terms"``)
    :param epochs: size of the fit per rollout, in passes over one rollout's worth of samples (None: the form's
        default, 4 for ``"joint"``, 16 for ``"terms"``)
    :param batch_size: the fit's minibatch size
    :param buffer_size: how many recent ``(s, a, r^i)`` samples the fit of ``λ`` draws from. The reward function
        does not change with the policy, so older samples remain valid targets and keep the estimator from
        over-fitting each rollout. ``0`` fits on the current rollout only. The replay grows with the samples
        written, up to this many rows of ``state_dim + joint action`` floats
    :param max_grad_norm: gradient-norm clip of each step (``None``: plain SGD, as the paper's listing). The default
        10 is never reached on Spread (largest norm seen: 3.9), but rewards or observations tens of times larger
        than ~1 slow the fit instead of making it diverge
    :param step: ``"sgd"`` (the paper's LMS step on the squared error) or ``"nlms"`` (normalised LMS: each sample's
        step is divided by ``ε + ‖φ‖²``; linear estimators only)
    :param net_arch: hidden sizes of the estimator's network (``[]``: linear)
    :param activation_fn: activation between its hidden layers
    :param architecture: ``"mlp"`` (default), ``"pooled"``
        (:class:`~sb3_deco.common.estimation.networks.AgentPooledEstimator`, for teams of interchangeable agents whose
        global state concatenates their observations; ``R(s, a; λ)`` only) or ``"features"``
        (:class:`~sb3_deco.common.estimation.linear_features.FeatureTableRegressor`, linear on feature tables)
    :param architecture_kwargs: what the architecture reads besides: for ``"features"``, ``joint_features``
        ``(S, A^N, K)`` for ``λ`` and ``own_features`` ``(N, S, A, L)`` for ``ζ``
    :param optimizer_class: the fit's optimiser (None: the form's default, plain SGD for ``"joint"``, so that no
        moments need mixing, and Adam for ``"terms"``)
    :param optimizer_kwargs: its keywords besides the learning rate
    :param mu_learning_rate: step size ``α_μ`` of the average-reward estimate ``μ`` (constant or ``StepDecay``)
    :param mu_source: what ``μ`` tracks: ``"reward"`` (the agent's own ``r^i``, Alg. 1 line 7 as written; ``r̄``
        for the Central baselines) or ``"estimate"`` (``r̂ = R(s, a; λ^i)`` on the same samples, before the local
        fit: the estimate the critic's TD error pairs ``μ`` with; Deco and Decentral only). An option of the online
        linear study (:mod:`sb3_deco.contrib.linear`)
    :param seed: seed of the shared initial ``λ`` (the same for every agent, so that averaging is meaningful);
        None: a team draws one from its seed, a learner built alone uses 0
    :param neighbours: the agents (indices in ``possible_agents``) whose actions ``R`` reads besides this agent's
        own. With ``form="joint"``: ``R(s, a^i, mean_j a^j; λ)``, of a size that does not grow with ``N`` and of one
        layout for every agent (needs equal action spaces). With ``form="terms"``: the agent's term reads the
        neighbourhood's actions side by side, and its estimate of ``r̄`` adds these neighbours' terms.
        ``TeamConfig(estimator_kappa=κ)`` sets the ``κ``-hop neighbourhood. None (default) reads the whole joint
        action, as the paper does. Needs the ``"mlp"`` architecture
    :param form: what the team-reward estimator is. ``"joint"`` (default, the paper's Eq. 3): one network
        ``R(s, a; λ^i)`` per agent, fitted to its own reward and averaged with its neighbours' by consensus, so that
        every ``λ^i`` tends to the fit of ``r̄``. ``"terms"``: ``r̄`` as the mean of per-agent terms,
        ``R(s, a) = (1/N) Σ_j R_j(s, a^{N_j})``; agent ``j`` fits its own term ``R_j`` to its own reward (which it
        observes exactly, so no consensus is needed for it), its term reads the actions of its ``κ``-hop
        neighbourhood ``N_j``, and agent ``i`` estimates ``r̄`` from the terms that its own action enters, those
        of its neighbourhood, which its neighbours send it (parameters only), the others' replaced by the mean
        reward ``μ``. A team sets ``κ = 1`` unless ``TeamConfig.estimator_kappa`` says otherwise
        (:ref:`algorithms-reward-terms`)
    :raises ValueError: naming the first field out of its range
    """

    learning_rate: float | StepDecay | None = None
    epochs: int | None = None
    batch_size: int = 256
    buffer_size: int = 100_000
    max_grad_norm: float | None = 10.0
    step: str = "sgd"
    net_arch: Sequence[int] = (64, 64)
    activation_fn: type[nn.Module] = nn.ReLU
    architecture: str = "mlp"
    architecture_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    optimizer_class: type[th.optim.Optimizer] | None = None
    optimizer_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    mu_learning_rate: float | StepDecay = 0.1
    mu_source: str = "reward"
    seed: int | None = None
    neighbours: Sequence[int] | None = None
    form: str = "joint"

    def __post_init__(self) -> None:
        if self.form not in ESTIMATOR_FORMS:
            raise ValueError(f"EstimatorConfig.form must be one of {ESTIMATOR_FORMS}, got {self.form!r}")
        for name, default in FORM_DEFAULTS[self.form].items():
            if getattr(self, name) is None:
                setattr(self, name, default)
        check_rate("EstimatorConfig.learning_rate", self.learning_rate)
        check_rate("EstimatorConfig.mu_learning_rate", self.mu_learning_rate)
        check_int("EstimatorConfig.epochs", self.epochs, 0)
        check_int("EstimatorConfig.batch_size", self.batch_size, 1)
        check_int("EstimatorConfig.buffer_size", self.buffer_size, 0)
        if self.max_grad_norm is not None:
            check_number("EstimatorConfig.max_grad_norm", self.max_grad_norm, 0.0, low_open=True, allow_inf=True)
        if self.step not in ESTIMATOR_STEPS:
            raise ValueError(f"EstimatorConfig.step must be one of {ESTIMATOR_STEPS}, got {self.step!r}")
        if self.mu_source not in MU_SOURCES:
            raise ValueError(f"EstimatorConfig.mu_source must be one of {MU_SOURCES}, got {self.mu_source!r}")
        if self.form == "terms" and self.architecture != "mlp":
            raise ValueError(f"EstimatorConfig.form='terms' needs the 'mlp' architecture, got {self.architecture!r}")
        if self.architecture not in ESTIMATOR_ARCHITECTURES:
            raise ValueError(
                f"EstimatorConfig.architecture (the estimator architecture) must be one of {ESTIMATOR_ARCHITECTURES}, "
                f"got {self.architecture!r}"
            )
        if isinstance(self.net_arch, str) or not all(isinstance(w, Integral) and w > 0 for w in self.net_arch):
            raise ValueError(f"EstimatorConfig.net_arch must be a list of positive layer sizes, got {self.net_arch!r}")
        self.net_arch = [int(w) for w in self.net_arch]  # one form, whichever sequence was given (and saved)
        for name in ("architecture_kwargs", "optimizer_kwargs"):
            if not isinstance(getattr(self, name), Mapping):
                raise ValueError(f"EstimatorConfig.{name} must be a dict, got {getattr(self, name)!r}")
        if self.seed is not None:
            check_int("EstimatorConfig.seed", self.seed, 0)
        if self.neighbours is not None:
            if isinstance(self.neighbours, str) or not all(isinstance(j, Integral) for j in self.neighbours):
                raise ValueError(f"EstimatorConfig.neighbours must be agent indices, got {self.neighbours!r}")
            self.neighbours = [int(j) for j in self.neighbours]
            if self.architecture != "mlp":
                raise ValueError("EstimatorConfig.neighbours needs the 'mlp' estimator (the others read every action)")

    @classmethod
    def make(cls, value: EstimatorConfig | Mapping[str, Any] | None) -> EstimatorConfig:
        """
        :param value: a config, a dict of its fields (as :meth:`to_dict` gives them, classes as text included), or
            None (the defaults)
        :return: the config
        :raises ValueError: for a dict key that is no field, or a class given as text outside torch (never imported)
        """
        if isinstance(value, EstimatorConfig):
            return value
        fields = dict(value or {})
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(fields) - known)
        if unknown:
            raise ValueError(f"estimator= has no field(s) {unknown}; the fields are {sorted(known)}")
        for name in CLASS_FIELDS:
            if isinstance(fields.get(name), str):
                module, _, qualname = fields[name].partition(":")
                if module.split(".")[0] != "torch":
                    raise ValueError(f"EstimatorConfig.{name}: {fields[name]!r} is not a torch class")
                fields[name] = getattr(importlib.import_module(module), qualname)
        return cls(**fields)

    def to_dict(self) -> dict[str, Any]:
        """
        :return: the fields by name, as a learner saves them: torch's classes as their ``module:name`` text, so that
            a config of plain values is plain data, which a safe load reads without unpickling anything
        """
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for name in CLASS_FIELDS:
            cls = out[name]
            if isinstance(cls, type) and cls.__module__.split(".")[0] == "torch":
                out[name] = f"{cls.__module__}:{cls.__qualname__}"
        return out


def flat_estimator_options(
    estimator_kwargs: Mapping[str, Any] | None = None, **flat: Any
) -> tuple[dict[str, Any], list[str]]:
    """
    :param estimator_kwargs: the former ``estimator_kwargs`` dict
    :param flat: the former flat keywords (:data:`FLAT_KEYWORDS`)
    :return: the config fields they set, and the former keywords that set them
    :raises ValueError: for a key of ``estimator_kwargs`` that no field takes
    """
    fields = {FLAT_KEYWORDS[name]: value for name, value in flat.items()}
    used = list(flat)
    if estimator_kwargs is not None:
        used.append("estimator_kwargs")
        unknown = sorted(set(estimator_kwargs) - set(KWARGS_FIELDS) - set(ARCHITECTURE_KEYS))
        if unknown:
            raise ValueError(f"estimator_kwargs has no key(s) {unknown}; pass estimator=EstimatorConfig(...) instead")
        fields.update({k: v for k, v in estimator_kwargs.items() if k in KWARGS_FIELDS})
        extra = {k: v for k, v in estimator_kwargs.items() if k in ARCHITECTURE_KEYS}
        if extra:
            fields["architecture_kwargs"] = extra
    return fields, used


def resolve_estimator_config(
    estimator: EstimatorConfig | Mapping[str, Any] | None, flat: dict[str, Any], owner: str
) -> EstimatorConfig:
    """
    The config of ``estimator=`` with the former flat keywords folded in, warning once if there are any.

    :param estimator: what was passed as ``estimator=``
    :param flat: the former keywords passed (removed from it), e.g. ``{"estimator_learning_rate": 0.1}``
    :param owner: who takes them, for the messages (``"QDeco"``, ``"DecoTeam"``)
    :return: the config
    :raises ValueError: for a field set both ways, or an unknown keyword
    :raises TypeError: for a keyword that is neither a field's former name nor ``estimator_kwargs``
    """
    unknown = sorted(set(flat) - set(FLAT_KEYWORDS) - {"estimator_kwargs"})
    if unknown:
        raise TypeError(f"{owner} got unexpected keyword argument(s) {unknown}")
    config = EstimatorConfig.make(estimator)
    if not flat:
        return config
    fields, used = flat_estimator_options(**flat)
    new = ", ".join(f"{k}=..." for k in fields)
    warnings.warn(
        f"{owner}: {'=, '.join(used)}= {'is' if len(used) == 1 else 'are'} deprecated; pass "
        f"estimator=EstimatorConfig({new})",
        DeprecationWarning,
        stacklevel=3,
    )
    if isinstance(estimator, Mapping):
        given = set(estimator)
    else:  # a config: the fields it sets away from their defaults
        defaults = EstimatorConfig()
        given = {f.name for f in dataclasses.fields(config) if getattr(config, f.name) != getattr(defaults, f.name)}
    both = sorted(given & set(fields))
    if both:
        raise ValueError(f"{owner}: {both} set both by estimator= and by deprecated flat keywords; use estimator=")
    try:
        return dataclasses.replace(config, **fields)
    except ValueError as exc:  # name the keyword that was passed, not the field it sets
        message = str(exc)
        for name, field in FLAT_KEYWORDS.items():
            message = message.replace(f"EstimatorConfig.{field} ", f"{name} ")
        raise ValueError(message) from None


def restore_estimator_config(attributes: dict[str, Any]) -> EstimatorConfig:
    """
    A learner's config after SB3's ``load`` has set its attributes from a zip: the saved dict of the fields, or, in
    a file saved before the config existed, the flat attributes (removed from ``attributes``).

    :param attributes: the learner's ``__dict__``
    :return: the config
    """
    value = attributes.get("estimator_config")
    flat = {name: attributes.pop(name) for name in (*FLAT_KEYWORDS, "estimator_kwargs") if name in attributes}
    if isinstance(value, EstimatorConfig) and not flat:
        return value
    fields, _ = flat_estimator_options(**flat)
    if isinstance(value, Mapping):
        return dataclasses.replace(EstimatorConfig.make(value), **fields)
    return EstimatorConfig(**fields)
