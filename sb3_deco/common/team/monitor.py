"""``TeamMonitor``: what a team records about its training, apart from how it trains.

It owns the per-copy episode counters, the last 100 team episodes, the team monitor CSV (SB3's ``Monitor`` format
with a ``score`` column), the team-level logger (TensorBoard's ``team`` folder), the estimators' R² against the
team reward and the summary line ``verbose=1`` prints. The agents' own loggers are theirs (SB3's), configured
here so that one run folder holds them all.
"""

from __future__ import annotations

import csv
import json
import os
import time
import warnings
from collections import deque
from typing import Any

import numpy as np
from stable_baselines3.common.logger import Logger, configure
from stable_baselines3.common.utils import get_latest_run_id

from sb3_deco.common.agent.base_algorithm import DecoOnPolicyAlgorithm
from sb3_deco.common.consensus.manager import ConsensusManager

#: The team warns once when its estimators' mean R² against ``r̄`` stays below :data:`LOW_R2` on each of
#: :data:`LOW_R2_ROLLOUTS` rollouts in a row. On Spread (Q- and V-Deco, tuned and default settings, private and the
#: paper's rewards) R² passed 0.1 at least once in every 20 rollouts from the first, noisy as it is early; on SUMO's
#: default traffic reward, which is no function of the current step, it stayed between −0.12 and 0.03 from the
#: fourth rollout to the twentieth.
LOW_R2, LOW_R2_ROLLOUTS = 0.1, 20


class TeamMonitor:
    """
    :param n_envs: env copies
    :param n_learners: the learners of this process
    """

    def __init__(self, n_envs: int, n_learners: int):
        self.n_envs = n_envs
        self.n_learners = n_learners
        #: The last 100 team episodes: ``r`` (team return), ``l`` (length), ``t`` (seconds), ``score``.
        self.ep_info_buffer: deque[dict[str, float]] = deque(maxlen=100)
        self.logger = Logger(None, [])
        #: What the last log dump recorded, ``key -> value``.
        self.last_metrics: dict[str, float] = {}
        self.t_start = time.time()
        self._file: Any = None
        self._writer: Any = None
        self._recent_r2: deque[float] = deque(maxlen=LOW_R2_ROLLOUTS)
        self._warned_low_r2 = False
        self.reset_episodes()

    def reset_episodes(self) -> None:
        """Forget the episodes in progress (after a reset of every copy)."""
        self._team_return = np.zeros(self.n_envs)
        self._score = np.zeros(self.n_envs)
        self._agent_return = np.zeros((self.n_envs, self.n_learners))
        self._length = np.zeros(self.n_envs, dtype=np.int64)

    # ------------------------------------------------------------------ files
    @staticmethod
    def numbered_run_dir(tensorboard_log: str, tb_log_name: str, reset_num_timesteps: bool) -> str:
        """:return: the TensorBoard run folder, numbered as SB3 numbers its runs"""
        run_id = get_latest_run_id(tensorboard_log, tb_log_name) + (1 if reset_num_timesteps else 0)
        return os.path.join(tensorboard_log, f"{tb_log_name}_{max(run_id, 1)}")

    def configure(
        self,
        models: dict[str, DecoOnPolicyAlgorithm],
        run_dir: str | None,
        team_folder: str,
        monitor_dir: str | None,
        reset_num_timesteps: bool,
        header: dict[str, Any] | None,
    ) -> None:
        """
        Point the agents' loggers and the team's at ``run_dir`` (nowhere when None) and open the monitor CSV.

        :param models: agent -> learner
        :param run_dir: the run folder (one sub-folder per agent and ``team_folder``)
        :param team_folder: the sub-folder of the team-level scalars
        :param monitor_dir: folder of ``team.monitor.csv`` (None: none is written)
        :param reset_num_timesteps: start a fresh CSV (else append to an existing one)
        :param header: the CSV's first-line JSON (``t_start`` is added); None writes no CSV in this process
        """
        if run_dir is not None:
            for agent, model in models.items():
                model.set_logger(configure(os.path.join(run_dir, agent), ["tensorboard"]))
            self.logger = configure(os.path.join(run_dir, team_folder), ["tensorboard"])
        else:
            for model in models.values():
                model.set_logger(Logger(None, []))
            self.logger = Logger(None, [])
        self.close()
        if monitor_dir is None or header is None:
            return
        os.makedirs(monitor_dir, exist_ok=True)
        path = os.path.join(monitor_dir, "team.monitor.csv")
        fresh = reset_num_timesteps or not os.path.exists(path)
        self._file = open(path, "w" if fresh else "a", newline="")  # noqa: SIM115
        if fresh:
            self._file.write(f"#{json.dumps({'t_start': self.t_start, **header})}\n")
        self._writer = csv.writer(self._file)
        if fresh:
            self._writer.writerow(["r", "l", "t", "score"])

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
        self._file = self._writer = None

    # ------------------------------------------------------------------ episodes
    def track(self, step: Any, learners: list[str], private: np.ndarray) -> list[list[dict[str, Any]]]:
        """
        Count one joint step; record the episodes that ended.

        :param step: the joint env step (``team_rewards``, ``scores``, ``dones``, ``truncated``, ``infos``,
            ``terminal_obs``)
        :param learners: this process's learners, in order
        :param private: ``(n_envs, n_learners)`` their rewards
        :return: per learner, per copy, SB3-style infos (``episode``, ``TimeLimit.truncated``,
            ``terminal_observation`` where a copy's episode ended)
        """
        self._team_return += step.team_rewards
        self._score += step.scores
        self._agent_return += private
        self._length += 1
        per_agent: list[list[dict[str, Any]]] = [[] for _ in learners]
        elapsed = round(time.time() - self.t_start, 6)
        for k in range(self.n_envs):
            done = bool(step.dones[k])
            if done:
                team_ep = {
                    "r": float(self._team_return[k]),
                    "l": int(self._length[k]),
                    "t": elapsed,
                    "score": float(self._score[k]),
                }
                self.ep_info_buffer.append(team_ep)
                if self._writer is not None:
                    self._writer.writerow([round(team_ep["r"], 6), team_ep["l"], elapsed, round(team_ep["score"], 6)])
            for i, agent in enumerate(learners):
                info = dict(step.infos[k][agent])
                if done:
                    info["TimeLimit.truncated"] = bool(step.truncated[k])
                    info["terminal_observation"] = step.terminal_obs[agent][k]
                    info["episode"] = {"r": float(self._agent_return[k, i]), "l": int(self._length[k]), "t": elapsed}
                per_agent[i].append(info)
            if done:
                self._team_return[k] = 0.0
                self._score[k] = 0.0
                self._agent_return[k] = 0.0
                self._length[k] = 0
        return per_agent

    # ------------------------------------------------------------------ scalars
    def record_estimator_error(self, models: dict[str, DecoOnPolicyAlgorithm]) -> None:
        """
        Log how well each agent's ``R(s, a; λ^i)`` predicts ``r̄`` on the rollout just collected (fresh steps,
        predicted with the λ of the last consensus). Only the logger sees ``r̄``; the Deco agents never train on it.
        """
        first = next(iter(models.values())).rollout_buffer
        states, joint, target = first.flat("states"), first.flat("joint_actions"), first.flat("team_rewards")
        variance = float(np.var(target))
        r2s, mses = [], []
        for agent, model in models.items():
            pred = model._estimate_team_reward(states, joint)  # the buffer holds inputs as the networks read them
            mse = float(np.mean((pred - target) ** 2))
            r2 = 1.0 - mse / variance if variance > 0 else float("nan")
            self.logger.record(f"team/estimator_r2/{agent}", r2)
            mses.append(mse)
            r2s.append(r2)
        self.logger.record("team/estimator_mse", float(np.mean(mses)))
        self.logger.record("team/estimator_r2", float(np.mean(r2s)))
        # A sum of neighbourhood terms stands μ in for the rest of the team, so its R² against r̄ is low by design
        # (about κ-hop neighbourhood / N): only the joint estimator is expected to explain r̄.
        if all(m.estimator is None or m.estimator.config.form == "joint" for m in models.values()):
            self._warn_if_estimators_fail(float(np.mean(r2s)))

    def _warn_if_estimators_fail(self, r2: float) -> None:
        if np.isnan(r2):  # a constant team reward on this rollout: nothing to explain
            return
        self._recent_r2.append(r2)
        best = max(self._recent_r2)
        if self._warned_low_r2 or len(self._recent_r2) < LOW_R2_ROLLOUTS or best >= LOW_R2:
            return
        self._warned_low_r2 = True
        warnings.warn(
            f"The reward estimators R(s, a; λ) explained less than {LOW_R2:.0%} of the team reward's variance on "
            f"each of the last {LOW_R2_ROLLOUTS} rollouts (best R² {best:.3f}; team/estimator_r2 logs it). Deco's "
            "critics and advantages are built on their estimate, which then carries little about the team. The "
            "reward may not be a function of the current state and joint action (a change in an accumulated "
            "quantity is not), or its scale may need normalize=True; a Decentral or Independent learner trains "
            "on the rewards themselves.",
            UserWarning,
            stacklevel=2,
        )

    def record_disagreement(self, key: str, vectors: dict[str, Any]) -> None:
        """Log the consensus disagreement of ``vectors`` under ``team/<key>``."""
        self.logger.record(f"team/{key}", ConsensusManager.disagreement(vectors))

    def dump(self, models: dict[str, DecoOnPolicyAlgorithm], iteration: int, num_timesteps: int, fps: float) -> None:
        """Dump every agent's logs and the team's (episodes, speed) at ``num_timesteps``."""
        for model in models.values():
            model.dump_logs(iteration)
        if self.ep_info_buffer:
            self.logger.record("team/ep_return_mean", float(np.mean([e["r"] for e in self.ep_info_buffer])))
            self.logger.record("team/ep_score_mean", float(np.mean([e["score"] for e in self.ep_info_buffer])))
            self.logger.record("team/ep_len_mean", float(np.mean([e["l"] for e in self.ep_info_buffer])))
        self.logger.record("time/fps", fps)
        self.logger.record("time/iterations", iteration)
        self.last_metrics = dict(self.logger.name_to_value)
        self.logger.dump(step=num_timesteps)

    def summary(self, iteration: int, num_timesteps: int, fps: float) -> str:
        """:return: the one-line summary ``verbose=1`` prints"""
        m = self.last_metrics
        parts = [f"iter {iteration:4d}", f"steps {num_timesteps:8d}", f"fps {fps:6.0f}"]
        if "team/ep_return_mean" in m:
            parts.append(f"team return {m['team/ep_return_mean']:8.2f}")
        if "team/estimator_r2" in m:
            parts.append(f"R(s,a) R² {m['team/estimator_r2']:6.3f}")
        if "team/consensus_disagreement" in m:
            parts.append(f"disagreement {m['team/consensus_disagreement']:.2e}")
        return " | ".join(parts)
