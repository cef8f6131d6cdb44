"""Short seeded training runs whose summaries must not change when the learner is refactored.

    python tests/data/make_reference_runs.py            # all configurations, written to this CPU class's file
    python tests/data/make_reference_runs.py NAME...    # rewrite only these
    python tests/data/make_reference_runs.py --check    # rerun them and compare with the stored file

:data:`CONFIGS` names a few seconds of training each, through the public API a user calls (:class:`DecoTeam` and
:class:`~sb3_deco.contrib.linear.BatchedLinearTeam`), chosen to cover what a change to the update loop, the reward
estimator, the consensus rule or the team's options could move: every algorithm family, Discrete and Box actions,
the stacked and the per-agent update, the κ-hop estimator, normalisation, per-agent random streams, W-MSR and
multi-round consensus with dropped edges, a batched env, a PettingZoo env, the linear experiment, CACC and the
credit bed. :func:`run` trains one and returns its summary (:func:`team_summary`, :func:`linear_summary`), which
``tests/test_reference_runs.py`` compares with ``==`` to ``reference_runs.json``.

Rewrite the file only for a change that is meant to move these numbers (``make_reference_runs.py NAME`` rewrites
that entry alone; say which in the changelog): rerunning it after a refactor would hide exactly what the test is
there to catch.

The summaries are bit-exact under what they assume: the same torch build (and its MKL), one thread, and
:data:`PINNED_ENV`, which the script sets by re-executing itself (:func:`run_pinned` does the same for the test).
With it, the runs gave the same bits with MKL held to AVX2 or SSE4.2 code, numpy's AVX-512 kernels off, and
OpenBLAS as Haswell, where MKL's own choice of kernels on this AVX-512 CPU changed every run's bits. Run on an
AVX2-only CPU (an AMD Zen 3), 13 of the 15 gave other digests of the trained policies, and nothing else differed:
each CPU class keeps its own file (:data:`REFERENCE_FILES`), and a new class's file is made from a commit whose
summaries matched an existing file, so that both record the same code.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterable
from typing import Any

import networkx as nx
import numpy as np
import torch as th

import sb3_deco
from sb3_deco import DecoTeam
from sb3_deco.common.schedules import StepDecay
from sb3_deco.contrib.linear import BatchedLinearTeam
from sb3_deco.contrib.linear.batched_team import squared_error_rate
from sb3_deco_envs import cacc, random_mdp, spread
from sb3_deco_envs.cacc_vec import VectorCACC
from sb3_deco_envs.credit_bed import CreditBed
from sb3_deco_envs.spread_vec import VectorSpread

HERE = os.path.dirname(os.path.abspath(__file__))


def cpu_class() -> str:
    """
    :return: ``"avx512"`` on an Intel x86 CPU with AVX-512, ``"avx2"`` on one with AVX2 only or on an AMD CPU with
        AVX2 (with or without AVX-512), else ``"other"``. The runs' policy bits differ between the first two even
        under :data:`PINNED_ENV` (the last bits of the actor-critic update's parameters; every logged value,
        estimate and return is the same), so each class has its own file. An AMD EPYC with AVX-512 gave the AVX2
        file's bits, not the AVX-512 file's: the kernels chosen for it are those of an AVX2 CPU
    """
    try:
        with open("/proc/cpuinfo") as f:
            lines = f.read().splitlines()
    except OSError:
        lines = []
    fields = {}
    for line in lines:  # the first processor's fields
        if not line.strip():
            break
        key, _, value = line.partition(":")
        fields[key.strip()] = value.strip()
    flags = fields.get("flags", "").split()
    intel = fields.get("vendor_id") == "GenuineIntel"
    return "avx512" if "avx512f" in flags and intel else "avx2" if "avx2" in flags else "other"


#: The file of the CPU class the file was made on (the first record came from an AVX-512 CPU).
REFERENCE_FILES = {
    "avx512": os.path.join(HERE, "reference_runs.json"),
    "avx2": os.path.join(HERE, "reference_runs.avx2.json"),
}
#: This CPU's file (None: no record was made on its class).
REFERENCE_FILE = REFERENCE_FILES.get(cpu_class())
#: Episode ``k`` of the evaluation is reset with ``EVAL_SEED + k``.
EVAL_SEED, EVAL_EPISODES = 1000, 2
#: Logged values that depend on the wall clock.
TIMING_PREFIX = "time/"


def _mpe_spread() -> Any:
    from mpe2 import simple_spread_v4

    return simple_spread_v4.parallel_env


#: env name -> (env spec for DecoTeam given the env's keywords, the communication graph on its agents)
ENVS: dict[str, tuple[Callable[..., Any], Callable[[], nx.Graph]]] = {
    "spread": (lambda **kw: lambda: spread.parallel_env(**kw), lambda: nx.cycle_graph(4)),
    "spread_complete": (lambda **kw: lambda: spread.parallel_env(**kw), lambda: nx.complete_graph(4)),
    "spread_vec": (lambda **kw: VectorSpread(**kw), lambda: nx.cycle_graph(4)),
    "mpe2_simple_spread_v4": (lambda **kw: lambda: _mpe_spread()(**kw), lambda: nx.cycle_graph(3)),
    "cacc_vec": (lambda **kw: VectorCACC(**kw), lambda: cacc.cacc_graph()),
    "credit_bed": (lambda **kw: lambda: CreditBed(**kw), lambda: nx.cycle_graph(8)),
}

#: name -> the run: ``algo`` (a class of :mod:`sb3_deco`), ``env`` (a key of :data:`ENVS`), ``env_kwargs``,
#: ``team`` (DecoTeam's keywords, learner options included) and ``budget`` (joint steps); ``linear`` runs
#: :class:`BatchedLinearTeam` for ``budget`` iterations instead.
CONFIGS: dict[str, dict[str, Any]] = {
    "spread_qdeco": dict(algo="QDeco", env="spread", team=dict(n_envs=2, batch_size=128), budget=768),
    "spread_qdeco_box_per_agent_normalized": dict(
        algo="QDeco",
        env="spread",
        env_kwargs=dict(continuous_actions=True),
        team=dict(n_envs=2, stack_agents=False, normalize=True),
        budget=768,
    ),
    "spread_vdeco_box_rounds_edge_drop": dict(
        algo="VDeco",
        env="spread",
        env_kwargs=dict(continuous_actions=True),
        team=dict(n_envs=2, consensus_kwargs=dict(rounds=4, fit_blocks=2, edge_drop_prob=0.2)),
        budget=768,
    ),
    "spread_vdeco_per_agent_agent_streams": dict(
        algo="VDeco", env="spread", team=dict(n_envs=2, stack_agents=False, rng_streams="agent"), budget=768
    ),
    "spread_qdeco_kappa1_wmsr": dict(
        algo="QDeco",
        env="spread_complete",
        team=dict(n_envs=2, estimator_kappa=1, consensus_kwargs=dict(aggregation="wmsr", trim=1, rounds=2)),
        budget=768,
    ),
    "spread_qcentral": dict(algo="QCentral", env="spread", team=dict(n_envs=2), budget=768),
    "spread_qdecentral": dict(algo="QDecentral", env="spread", team=dict(n_envs=2), budget=768),
    "spread_qindependent": dict(algo="QIndependent", env="spread", team=dict(n_envs=2), budget=768),
    "spread_vindependent_obs": dict(
        algo="VIndependent", env="spread", team=dict(n_envs=2, critic_input="obs"), budget=768
    ),
    "spread_vec_vdeco": dict(algo="VDeco", env="spread_vec", team=dict(n_envs=8), budget=2048),
    "mpe2_spread_qdeco": dict(algo="QDeco", env="mpe2_simple_spread_v4", team=dict(n_envs=2), budget=512),
    "cacc_vec_qdeco": dict(algo="QDeco", env="cacc_vec", team=dict(n_envs=8), budget=2048),
    "credit_bed_qdeco": dict(algo="QDeco", env="credit_bed", team=dict(n_envs=2), budget=768),
    "linear_qdeco": dict(linear=True, algo="QDeco", budget=600),
    # Today the linear team mixes with the plain weighted mean even under aggregation="wmsr": a fix that makes it
    # trim changes this entry, and should change no other.
    "linear_vdeco_wmsr": dict(linear=True, algo="VDeco", consensus_kwargs=dict(aggregation="wmsr", trim=1), budget=600),
}


# ------------------------------------------------------------------ hashing
def tensor_digest(value: th.Tensor | np.ndarray) -> str:
    """:return: sha256 of an array's dtype, shape and bytes"""
    array = value.detach().cpu().numpy() if isinstance(value, th.Tensor) else np.asarray(value)
    array = np.ascontiguousarray(array)
    digest = hashlib.sha256(f"{array.dtype.str}{array.shape}".encode())
    digest.update(array.tobytes())
    return digest.hexdigest()


def _tensors(obj: Any) -> Iterable[th.Tensor | np.ndarray]:
    """Every tensor and array inside nested dicts, lists and tuples (a state dict, an optimiser's, a random state)."""
    if isinstance(obj, (th.Tensor, np.ndarray)):
        yield obj
    elif isinstance(obj, dict):
        for value in obj.values():
            yield from _tensors(value)
    elif isinstance(obj, (list, tuple)):
        for value in obj:
            yield from _tensors(value)


def multiset_digest(obj: Any) -> str:
    """
    :return: sha256 of the sorted digests of every tensor in ``obj``: the values decide it, not the names or the
        order they are stored under, so that a refactor which renames or regroups parameters keeps it
    """
    return hashlib.sha256("".join(sorted(tensor_digest(t) for t in _tensors(obj))).encode()).hexdigest()


def global_random_digest() -> str:
    """:return: sha256 of the global torch and numpy random states (how many numbers training drew)"""
    state = np.random.get_state()  # noqa: NPY002 (the global stream SB3's set_random_seed seeds)
    return multiset_digest([th.random.get_rng_state(), np.asarray(state[1]), np.asarray(state[2:4])])


# ------------------------------------------------------------------ summaries
def agent_summary(model: Any) -> dict[str, Any]:
    """
    One agent after training, from the learner's public surface (SB3's ``policy`` and ``get_parameters``, the
    consensus vector, ``μ``, the reward estimate); see ``team_summary``.
    """
    out: dict[str, Any] = {
        "policy": multiset_digest(model.policy.state_dict()),
        "saved_parameters": multiset_digest(model.get_parameters()),
        "mu": float(model.mu),
    }
    vector = model.consensus_vector()
    out["consensus_vector"] = None if vector is None else tensor_digest(vector)
    if model.uses_reward_estimator:
        rng = np.random.default_rng(0)
        states = rng.uniform(-1, 1, (3, model.state_dim)).astype(np.float32)
        joint = rng.uniform(0, 1, (3, model.joint_action_dim)).astype(np.float32)
        out["reward_estimates"] = np.asarray(model.predict_team_reward(states, joint), np.float64).ravel().tolist()
    if model.random_state is not None:
        out["random_streams"] = multiset_digest(model.random_state)
    return out


def team_summary(team: DecoTeam) -> dict[str, Any]:
    """
    :return: ``num_timesteps``; ``metrics``, the team's last logged values (timing left out); ``random``, the
        global random states after training; ``eval_returns``, the deterministic team returns on fixed seeds;
        and per agent: ``policy`` (actor and critic), ``saved_parameters`` (everything SB3's ``get_parameters``
        saves: policy, estimators and optimisers), ``consensus_vector``, ``mu``, ``reward_estimates`` on fixed
        inputs, ``random_streams`` (with ``rng_streams="agent"``). The digests ignore names and order
        (:func:`multiset_digest`); the floats are exact.
    """
    metrics = {k: float(v) for k, v in sorted(team.last_metrics.items()) if not k.startswith(TIMING_PREFIX)}
    summary = {"num_timesteps": int(team.num_timesteps), "metrics": metrics, "random": global_random_digest()}
    summary["agents"] = {agent: agent_summary(model) for agent, model in team.models.items()}
    returns = team.evaluate(EVAL_EPISODES, seed=EVAL_SEED, return_episode_rewards=True)
    summary["eval_returns"] = np.asarray(returns, np.float64).tolist()
    return summary


def linear_summary(team: BatchedLinearTeam) -> dict[str, Any]:
    """:return: the linear team's iteration count, running average reward, ``μ`` and a digest per parameter"""
    parameters = team.parameters()
    return {
        "t": int(team.t),
        "running_average_reward": float(team.running_average_reward),
        "mu": parameters.pop("mu").tolist(),
        "parameters": {name: tensor_digest(value) for name, value in parameters.items()},
        "policies": tensor_digest(team.policies()),
    }


# ------------------------------------------------------------------ running
def build_team(config: dict[str, Any]) -> DecoTeam:
    """:return: the configuration's team, untrained"""
    make_env, make_graph = ENVS[config["env"]]
    team_kwargs = dict(config.get("team", {}))
    return DecoTeam(getattr(sb3_deco, config["algo"]), make_env(**config.get("env_kwargs", {})), make_graph(),
                    seed=0, **team_kwargs)  # fmt: skip


def build_linear_team(config: dict[str, Any]) -> BatchedLinearTeam:
    """:return: the paper's linear experiment at seed 0 (its step sizes ``β_t = 1/t^0.95``, ``α_t = 1/t^0.85``)"""
    env = random_mdp.parallel_env(seed=0)
    graph = random_mdp.random_connected_graph(env.n_agents, 0.4, seed=0)
    alpha = StepDecay(1.0, 0.85)
    return BatchedLinearTeam(
        getattr(sb3_deco, config["algo"]),
        env,
        graph,
        learning_rate=StepDecay(1.0, 0.95),
        critic_learning_rate=alpha,
        estimator_learning_rate=squared_error_rate(alpha),  # Alg. 1's λ step with α_t, as the study's
        mu_learning_rate=alpha,
        consensus_kwargs={"rounds": 1, "edge_drop_prob": 0.3, **config.get("consensus_kwargs", {})},
        seed=0,
    )


def run(name: str) -> dict[str, Any]:
    """
    Train configuration ``name`` of :data:`CONFIGS` from its seed, on one torch thread.

    :return: its summary (JSON-able: plain floats, ints, strings and lists)
    """
    config = CONFIGS[name]
    previous = th.get_num_threads()
    th.set_num_threads(1)
    try:
        with warnings.catch_warnings():
            # Old keyword spellings stay accepted with a DeprecationWarning; the numbers are what is compared.
            warnings.simplefilter("ignore", DeprecationWarning)
            if config.get("linear"):
                linear = build_linear_team(config)
                linear.learn(config["budget"])
                return linear_summary(linear)
            team = build_team(config)
            try:
                team.learn(config["budget"])
                return team_summary(team)
            finally:
                team.close()
    finally:
        th.set_num_threads(previous)


#: Pinned for the reruns: MKL's conditional-reproducibility mode and ATen's scalar kernels give the same bits on any
#: x86-64 CPU (MKL otherwise picks its matrix-product kernels by instruction set, and they round differently).
PINNED_ENV = {"MKL_CBWR": "COMPATIBLE", "ATEN_CPU_CAPABILITY": "default", "OMP_NUM_THREADS": "1"}


def _pinned() -> bool:
    return all(os.environ.get(key) == value for key, value in PINNED_ENV.items())


def run_pinned(names: list[str]) -> dict[str, Any]:
    """
    Run configurations in a fresh interpreter under :data:`PINNED_ENV` (MKL reads it when it loads, so a process
    that has imported torch cannot set it).

    :return: name -> summary, as read back from JSON
    :raises RuntimeError: when the run fails (with the end of its error output)
    """
    command = [sys.executable, os.path.abspath(__file__), "--json", *names]
    done = subprocess.run(command, env={**os.environ, **PINNED_ENV}, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"reference runs {names} failed (exit {done.returncode}): {done.stderr[-3000:]}")
    return json.loads(done.stdout)


def _commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=HERE, capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.strip()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("names", nargs="*", help="configurations to run (default: all); only these are rewritten")
    parser.add_argument("--check", action="store_true", help="compare with the file instead of writing it")
    parser.add_argument("--json", action="store_true", help="print the summaries instead of writing them")
    parser.add_argument("--file", default=REFERENCE_FILE, help="the summaries' file (default: this CPU class's)")
    args = parser.parse_args()
    if not _pinned():
        os.execve(
            sys.executable, [sys.executable, os.path.abspath(__file__), *sys.argv[1:]], {**os.environ, **PINNED_ENV}
        )
    unknown = sorted(set(args.names) - set(CONFIGS))
    if unknown:
        parser.error(f"unknown configurations {unknown}; choose from {list(CONFIGS)}")
    if args.file is None:
        parser.error(f"no reference file for this CPU class ({cpu_class()!r}): name one with --file")
    names = args.names or list(CONFIGS)
    summaries, seconds = {}, {}
    for name in names:
        start = time.process_time()
        summaries[name] = run(name)
        seconds[name] = time.process_time() - start
        print(f"{name}: {seconds[name]:.1f} CPU-s", file=sys.stderr, flush=True)
    print(f"total: {sum(seconds.values()):.1f} CPU-s", file=sys.stderr)
    if args.json:
        json.dump(summaries, sys.stdout)
        return
    # Through JSON, as the test compares (a tuple would otherwise differ from its stored list).
    summaries = json.loads(json.dumps(summaries))
    record: dict[str, Any] = {"library_version": None, "torch": None, "made_at": {}, "runs": {}}
    if args.check or args.names:
        with open(args.file) as f:
            record = json.load(f)
    if args.check:
        differ = [n for n in names if summaries[n] != record["runs"].get(n)]
        print("differ: " + (", ".join(differ) if differ else "none"))
        sys.exit(1 if differ else 0)
    record.update(library_version=sb3_deco.__version__, torch=th.__version__, cpu_class=cpu_class())
    commit = _commit()
    for name in names:
        record["runs"][name], record["made_at"][name] = summaries[name], commit
    with open(args.file, "w") as f:
        json.dump(record, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    main()
