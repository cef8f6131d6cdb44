"""Team-level callbacks: crash-safe team checkpoints and periodic team evaluation.

SB3 callbacks passed to :meth:`DecoTeam.learn` run per agent (agent 0 gets the object, the others deep copies), as
they would on N single-agent learners: ``CheckpointCallback`` then writes per-agent zips, but no ``team.json``. The
callbacks here run **once per team**, after every rollout's update (local fits, consensus, every agent's ``train``),
where all agents' parameters and step counts are consistent. Pass them in the same ``callback`` list.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_deco.common.team.callback import TeamCallback
from sb3_deco.common.team.persistence import save_checkpoint, team_folder

if TYPE_CHECKING:
    pass

#: The best team's record in its version folder: step, mean return and the evaluation seeds.
BEST_FILE = "best.json"


def _due(steps: int, last: int, every: int) -> bool:
    """Whether a multiple of ``every`` joint steps was crossed since ``last``."""
    return steps // every > last // every


class TeamCheckpointCallback(TeamCallback):
    """
    Save the whole team every ``save_freq`` joint steps into a crash-safe checkpoint folder
    (:func:`~sb3_deco.common.team.persistence.save_checkpoint`: versioned folders and an atomically replaced ``LATEST``
    pointer), at the end of training, and when training is interrupted. ``DecoTeam.load(save_path, env)`` loads the
    latest complete version; ``learn(remaining, reset_num_timesteps=False)`` then continues the step counters, the
    learning-rate schedules, the consensus draws and (``include_replay``) the estimators' reward replays.

    A checkpoint is taken at the first update after each multiple of ``save_freq`` (updates happen once per rollout).
    One taken on an interrupt holds the parameters of the last finished update and the step count at the interrupt.

    :param save_freq: joint env steps between checkpoints
    :param save_path: the checkpoint folder
    :param include_replay: also save the reward replays (megabytes per agent; needed for an exact resume)
    :param keep: versions to keep (None: all)
    :param save_on_interrupt: save when ``learn`` is interrupted (Ctrl-C, an error)
    :param verbose: 1 prints each save
    """

    def __init__(
        self,
        save_freq: int,
        save_path: str,
        include_replay: bool = True,
        keep: int | None = 2,
        save_on_interrupt: bool = True,
        verbose: int = 0,
    ):
        super().__init__(verbose)
        if int(save_freq) < 1:
            raise ValueError(f"save_freq must be a positive number of joint steps, got {save_freq!r}")
        self.save_freq, self.save_path = int(save_freq), save_path
        self.include_replay, self.keep, self.save_on_interrupt = include_replay, keep, save_on_interrupt
        self._last = 0
        self.last_saved: str | None = None

    def _on_training_start(self) -> None:
        self._last = self.num_timesteps

    def save(self) -> str:
        """
        Save now.

        :return: the version folder written
        """
        assert self.team is not None
        self.last_saved = save_checkpoint(self.team, self.save_path, self.include_replay, self.keep)
        self._last = self.num_timesteps
        if self.verbose >= 1:
            print(f"saved team checkpoint {self.last_saved}")
        return self.last_saved

    def _on_update(self) -> bool:
        if _due(self.num_timesteps, self._last, self.save_freq):
            self.save()
        return True

    def _on_training_end(self, interrupted: bool) -> None:
        if interrupted and not self.save_on_interrupt:
            return
        if self.last_saved is None or self._last != self.num_timesteps:
            self.save()


class TeamEvalCallback(TeamCallback):
    """
    Evaluate the team every ``eval_freq`` joint steps on fixed reset seeds, like SB3's ``EvalCallback``: log
    ``eval/mean_return`` (and ``eval/mean_score``, ``eval/mean_ep_length``) to the team's logger, append to
    ``log_path/evaluations.npz`` (``timesteps``, ``results``: one row of episode returns per evaluation,
    ``scores``, ``ep_lengths``), and keep the best team so far in ``best_model_save_path`` (a checkpoint folder that
    ``DecoTeam.load`` reads, with ``best.json``: the step, mean return and the seeds to reproduce it).

    The evaluation runs on the team's evaluation env (a fresh copy from the factory, or the batched env's
    ``make_parallel_env()``); episode ``k`` is reset with ``eval_seed + k`` every time, so evaluations compare the
    same episodes.

    :param eval_freq: joint env steps between evaluations
    :param n_eval_episodes: episodes per evaluation
    :param eval_seed: reset seed of the first episode
    :param deterministic: act with the policies' modes
    :param best_model_save_path: where to keep the best team (None: not kept)
    :param log_path: folder of ``evaluations.npz`` (None: not written)
    :param verbose: 1 prints each evaluation
    """

    def __init__(
        self,
        eval_freq: int,
        n_eval_episodes: int = 20,
        eval_seed: int = 0,
        deterministic: bool = True,
        best_model_save_path: str | None = None,
        log_path: str | None = None,
        verbose: int = 0,
    ):
        super().__init__(verbose)
        if int(eval_freq) < 1:
            raise ValueError(f"eval_freq must be a positive number of joint steps, got {eval_freq!r}")
        self.eval_freq, self.n_eval_episodes, self.eval_seed = int(eval_freq), int(n_eval_episodes), eval_seed
        self.deterministic = deterministic
        self.best_model_save_path, self.log_path = best_model_save_path, log_path
        self.best_mean_return = -np.inf
        self.last_mean_return: float | None = None
        self.timesteps: list[int] = []
        self.results: list[list[float]] = []
        self.scores: list[list[float]] = []
        self.ep_lengths: list[list[int]] = []
        self._last = 0

    def _on_training_start(self) -> None:
        self._last = self.num_timesteps

    def evaluate(self) -> float:
        """
        Evaluate now (logs, writes, keeps the best).

        :return: the mean team return
        """
        team = self.team
        assert team is not None
        stats = team.evaluate_episodes(self.n_eval_episodes, self.deterministic, self.eval_seed)
        mean = float(np.mean(stats.returns))
        self.last_mean_return = mean
        self.timesteps.append(team.num_timesteps)
        self.results.append([float(r) for r in stats.returns])
        self.scores.append([float(s) for s in stats.scores])
        self.ep_lengths.append([int(n) for n in stats.lengths])
        team.logger.record("eval/mean_return", mean)
        team.logger.record("eval/mean_score", float(np.mean(stats.scores)))
        team.logger.record("eval/mean_ep_length", float(np.mean(stats.lengths)))
        if self.log_path is not None:
            os.makedirs(self.log_path, exist_ok=True)
            np.savez(
                os.path.join(self.log_path, "evaluations.npz"),
                timesteps=np.array(self.timesteps),
                results=np.array(self.results),
                scores=np.array(self.scores),
                ep_lengths=np.array(self.ep_lengths),
            )
        if self.verbose >= 1:
            print(
                f"eval at {team.num_timesteps} joint steps: mean team return {mean:.2f} ± {np.std(stats.returns):.2f}"
            )
        if mean > self.best_mean_return:
            self.best_mean_return = mean
            if self.best_model_save_path is not None:
                self._save_best(mean)
        self._last = team.num_timesteps
        return mean

    def _save_best(self, mean: float) -> None:
        assert self.team is not None and self.best_model_save_path is not None
        record: dict[str, Any] = {
            "num_timesteps": self.team.num_timesteps,
            "mean_return": mean,
            "n_eval_episodes": self.n_eval_episodes,
            "eval_seed": self.eval_seed,
            "deterministic": self.deterministic,
        }
        # Written inside the version before LATEST moves, so a crash never leaves a best team without its record.
        save_checkpoint(
            self.team, self.best_model_save_path, include_replay=False, keep=1, extra_json={BEST_FILE: record}
        )
        if self.verbose >= 1:
            print(f"new best team ({mean:.2f}) saved in {team_folder(self.best_model_save_path)}")

    def _on_update(self) -> bool:
        if _due(self.num_timesteps, self._last, self.eval_freq):
            self.evaluate()
        return True
