"""Team checkpoints that survive crashes, exact resume, the team evaluation callback, save paths."""

import builtins
import contextlib
import functools
import hashlib
import io
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import networkx as nx
import numpy as np
import pytest
import torch as th

from sb3_deco import DecoTeam, QDeco, TeamCallback, TeamCheckpointCallback, TeamEvalCallback, VDeco
from sb3_deco.common.schedules import StepDecay
from sb3_deco.common.team.persistence import LATEST_FILE, save_checkpoint, team_folder, version_steps
from tests import conftest
from tests.conftest import TinyTeamEnv

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROLLOUT = 2 * 8  # n_envs * n_steps joint steps per update
KWARGS = dict(
    n_envs=2,
    n_steps=8,
    batch_size=16,
    n_epochs=1,
    estimator_batch_size=16,
    learning_rate=lambda progress: 1e-3 * progress,
    estimator_learning_rate=StepDecay(0.1, 0.5),
    consensus={"edge_drop_prob": 0.3},
    seed=0,
)


make_team = functools.partial(conftest.make_team, graph=nx.cycle_graph(4), env_kwargs={"n_agents": 4}, **KWARGS)


class Snapshot(TeamCallback):
    """Records the state a resumed run must reproduce, after the update at ``at`` joint steps."""

    def __init__(self, at):
        super().__init__()
        self.at, self.state = at, None

    def _on_update(self):
        if self.num_timesteps == self.at:
            self.state = team_state(self.team)
        return True


def team_state(team):
    state = {"num_timesteps": team.num_timesteps, "rng": team.consensus.rng_state()}
    for agent, model in team.models.items():
        replay = model.estimator.replay
        state[agent] = {
            "num_timesteps": model.num_timesteps,
            "progress": model._current_progress_remaining,
            "mu": model.mu,
            "replay": (replay["inputs"].clone(), replay["targets"].clone(), replay["pos"], replay["size"]),
            "params": th.nn.utils.parameters_to_vector(model.policy.parameters()).detach().clone(),
        }
    return state


def test_resume_continues_counters_schedules_consensus_draws_and_replay(tmp_path):
    snapshot = Snapshot(at=2 * ROLLOUT)
    ckpt = TeamCheckpointCallback(save_freq=2 * ROLLOUT, save_path=str(tmp_path / "ckpt"), keep=None)
    make_team().learn(4 * ROLLOUT, callback=[ckpt, snapshot])
    assert sorted(os.listdir(tmp_path / "ckpt")) == [LATEST_FILE, "v000000000032", "v000000000064"]
    want = snapshot.state

    resumed = DecoTeam.load(str(tmp_path / "ckpt" / "v000000000032"), env=lambda: TinyTeamEnv(n_agents=4))
    assert resumed.num_timesteps == want["num_timesteps"] == 2 * ROLLOUT
    assert resumed.consensus.rng_state() == want["rng"]
    for agent, model in resumed.models.items():
        w = want[agent]
        assert model.num_timesteps == w["num_timesteps"] and model.mu == w["mu"]
        inputs, targets, pos, size = w["replay"]
        replay = model.estimator.replay
        assert (replay["pos"], replay["size"]) == (pos, size)
        assert th.equal(replay["inputs"], inputs) and th.equal(replay["targets"], targets)
        assert th.equal(th.nn.utils.parameters_to_vector(model.policy.parameters()), w["params"])
    # The schedules go on where they were: one update later, progress and rates match the uninterrupted run's
    # (learn gets the steps still to run of the original budget, as in SB3).
    later, resumed_later = Snapshot(at=3 * ROLLOUT), Snapshot(at=3 * ROLLOUT)
    make_team().learn(4 * ROLLOUT, callback=[later])
    resumed.learn(2 * ROLLOUT, reset_num_timesteps=False, callback=[resumed_later])
    for agent, model in resumed.models.items():
        assert resumed_later.state[agent]["progress"] == pytest.approx(later.state[agent]["progress"]) == 0.25
        assert model.num_timesteps == 4 * ROLLOUT
    rate = resumed.models["agent_0"].estimator_optimizer.param_groups[0]["lr"]
    assert rate == pytest.approx(StepDecay(0.1, 0.5).at(4 * ROLLOUT // 2))


def test_a_checkpoint_folder_loads_its_latest_version(tmp_path):
    ckpt = TeamCheckpointCallback(save_freq=ROLLOUT, save_path=str(tmp_path / "ckpt"))
    team = make_team(VDeco).learn(3 * ROLLOUT, callback=ckpt)
    assert len([n for n in os.listdir(tmp_path / "ckpt") if n.startswith("v")]) == 2  # keep=2
    loaded = DecoTeam.load(str(tmp_path / "ckpt"), env=lambda: TinyTeamEnv(n_agents=4))
    assert loaded.num_timesteps == team.num_timesteps == 3 * ROLLOUT


class Interrupt(TeamCallback):
    def _on_update(self):
        if self.num_timesteps >= 2 * ROLLOUT:
            raise KeyboardInterrupt
        return True


def test_ctrl_c_leaves_a_loadable_checkpoint(tmp_path):
    ckpt = TeamCheckpointCallback(save_freq=100 * ROLLOUT, save_path=str(tmp_path / "ckpt"))
    with pytest.raises(KeyboardInterrupt):
        make_team().learn(10 * ROLLOUT, callback=[ckpt, Interrupt()])
    loaded = DecoTeam.load(str(tmp_path / "ckpt"), env=lambda: TinyTeamEnv(n_agents=4))
    assert loaded.num_timesteps == 2 * ROLLOUT


SAVER = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {root!r})
    import networkx as nx
    from sb3_deco import DecoTeam, QDeco
    from sb3_deco.common.team.persistence import save_checkpoint
    from tests.conftest import TinyTeamEnv
    team = DecoTeam(QDeco, lambda: TinyTeamEnv(n_agents=4), nx.cycle_graph(4), n_envs=2, n_steps=8, batch_size=16,
                    n_epochs=1, estimator_batch_size=16, seed=0)
    team.learn(16)
    print("ready", flush=True)
    while True:  # saves back to back, so that a kill lands inside one; every step is saved twice
        for again in (False, True):
            if not again:
                for model in team.models.values():
                    model.num_timesteps += 1
            save_checkpoint(team, sys.argv[1], include_replay=True, keep=2)
    """
)


def test_sigkill_during_a_checkpoint_save_leaves_a_complete_version(tmp_path):
    script = tmp_path / "saver.py"
    script.write_text(SAVER.format(root=ROOT))
    rng = np.random.default_rng(0)
    for trial in range(2):  # the crash at every single step of a save is tested below, without a process
        root = tmp_path / f"ckpt{trial}"
        proc = subprocess.Popen([sys.executable, str(script), str(root)], stdout=subprocess.PIPE, cwd=ROOT)
        assert proc.stdout.readline().strip() == b"ready"
        while not (root / LATEST_FILE).exists():
            time.sleep(0.01)
        time.sleep(float(rng.uniform(0.05, 0.6)))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        folder = team_folder(str(root))
        loaded = DecoTeam.load(str(root), env=lambda: TinyTeamEnv(n_agents=4))
        # One version, whole: every agent's zip carries the step count the version is named after.
        steps = version_steps(os.path.basename(folder))
        assert {m.num_timesteps for m in loaded.models.values()} == {steps}
        assert loaded.num_timesteps == steps


# ------------------------------------------------------------------ fault injection: a crash at each step of a save
class Crash(BaseException):
    """A simulated kill: a BaseException, so that no ``except Exception`` or ``ignore_errors`` handler absorbs it."""


@contextlib.contextmanager
def crash_at(k, kill=False):
    """
    Count the save's file-system steps (opening a file for writing, each ``torch.save``, ``fsync``, ``mkdir``,
    ``rename``, ``replace``, ``unlink``, ``rmdir``) and crash at step ``k``: a file opened for writing is left
    empty, a ``torch.save`` half written, any other step not done. Yields the counter (its final value is the
    number of steps of a save that did not crash).

    :param kill: every later step fails too, as after a SIGKILL (the save's clean-up handlers do nothing);
        otherwise they run, as after a ``KeyboardInterrupt``
    """
    calls = [0]

    def due():
        calls[0] += 1
        return calls[0] == k or (kill and 0 < k < calls[0])

    def wrap(real):
        def step(*args, **kwargs):
            if due():
                raise Crash
            return real(*args, **kwargs)

        return step

    real_open, real_save = io.open, th.save

    def open_(file, mode="r", *args, **kwargs):
        if any(c in mode for c in "wax+") and due():
            real_open(file, mode, *args, **kwargs).close()
            raise Crash
        return real_open(file, mode, *args, **kwargs)

    def save(obj, f, *args, **kwargs):
        if due():
            blob = io.BytesIO()
            real_save(obj, blob, *args, **kwargs)
            data = blob.getvalue()[: len(blob.getvalue()) // 2]
            if isinstance(f, (str, os.PathLike)):
                with real_open(f, "wb") as out:
                    out.write(data)
            else:
                f.write(data)
            raise Crash
        return real_save(obj, f, *args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(io, "open", open_)
        mp.setattr(builtins, "open", open_)
        mp.setattr(th, "save", save)
        for name in ("fsync", "mkdir", "rename", "replace", "unlink", "remove", "rmdir"):
            mp.setattr(os, name, wrap(getattr(os, name)))
        yield calls


def tree_digest(folder):
    digest = hashlib.sha256()
    for name in sorted(os.listdir(folder)):
        digest.update(name.encode() + (pathlib.Path(folder) / name).read_bytes())
    return digest.hexdigest()


def small_team():
    env = lambda: TinyTeamEnv(n_agents=2)  # noqa: E731
    team = DecoTeam(
        QDeco,
        env,
        nx.path_graph(2),
        n_steps=8,
        batch_size=8,
        n_epochs=1,
        estimator_batch_size=8,
        seed=0,
        config={"rng_streams": "agent"},
    )
    return team.learn(16), env


@pytest.mark.parametrize("case", ["first save", "new step", "same step again"])
def test_a_crash_at_any_step_of_a_save_leaves_latest_naming_a_complete_version(tmp_path, case):
    team, env = small_team()
    template = tmp_path / "template"
    extra = {"best.json": {"mean_return": 1.0}}  # extra files are part of the same atomic save
    if case != "first save":
        save_checkpoint(team, str(template), keep=1, extra_json=extra)
    else:
        template.mkdir()
    before = {"first save": None, "new step": team.num_timesteps, "same step again": team.num_timesteps}[case]
    if case == "new step":
        team.learn(16, reset_num_timesteps=False)
    else:  # the same step saved with other parameters, so that the two versions differ
        with th.no_grad():
            team.models["agent_1"].policy.action_net.bias.add_(1.0)
    new_params = {
        a: th.nn.utils.parameters_to_vector(m.policy.parameters()).detach().clone() for a, m in team.models.items()
    }
    old_digest = tree_digest(team_folder(str(template))) if case != "first save" else None

    shutil.copytree(template, tmp_path / "count")
    with crash_at(0) as counter:  # counts the steps of a save that does not crash
        save_checkpoint(team, str(tmp_path / "count"), keep=1, extra_json=extra)
    n_steps = counter[0]
    assert n_steps > 20
    seen = {}
    for k in range(1, n_steps + 1):
        root = tmp_path / f"k{k}"
        shutil.copytree(template, root)
        with pytest.raises(Crash), crash_at(k):
            save_checkpoint(team, str(root), keep=1, extra_json=extra)
        if not (root / LATEST_FILE).exists():
            assert case == "first save", k  # nothing was complete yet, and nothing claims to be
            continue
        folder = team_folder(str(root))  # raises if LATEST names a missing or incomplete folder
        assert json.loads((pathlib.Path(folder) / "best.json").read_text()) == extra["best.json"], k
        digest = tree_digest(folder)
        if digest not in seen:  # a byte-identical version loads the same: load each distinct one once
            loaded = DecoTeam.load(str(root), env=env)
            steps = {m.num_timesteps for m in loaded.models.values()}
            assert steps == {loaded.num_timesteps} == {version_steps(os.path.basename(folder))}
            params = {a: th.nn.utils.parameters_to_vector(m.policy.parameters()) for a, m in loaded.models.items()}
            # Saved and loaded parameters are the same bytes (no arithmetic in between): exact equality holds.
            if all(th.equal(params[a], new_params[a]) for a in params):
                seen[digest] = "new"
            else:  # else it is the version that was there before, byte for byte
                assert digest == old_digest and loaded.num_timesteps == before, k
                seen[digest] = "old"
        if case == "same step again":  # the next save clears what the crash left, and keeps one version
            save_checkpoint(team, str(root), keep=1)
            assert sorted(n for n in os.listdir(root) if version_steps(n) is None) == [LATEST_FILE]
            assert len(os.listdir(root)) == 2
    # A crash before the pointer moved keeps the old version; one after, the new one.
    assert set(seen.values()) <= {"new"} if case == "first save" else set(seen.values()) == {"old", "new"}


def test_eval_callback_keeps_a_best_team_that_reproduces_its_score(tmp_path):
    evaluator = TeamEvalCallback(
        eval_freq=ROLLOUT,
        n_eval_episodes=5,
        eval_seed=123,
        best_model_save_path=str(tmp_path / "best"),
        log_path=str(tmp_path / "eval"),
    )
    make_team().learn(3 * ROLLOUT, callback=evaluator)
    logged = np.load(tmp_path / "eval" / "evaluations.npz")
    assert list(logged["timesteps"]) == [ROLLOUT, 2 * ROLLOUT, 3 * ROLLOUT]
    assert logged["results"].shape == (3, 5)
    best = DecoTeam.load(str(tmp_path / "best"), env=lambda: TinyTeamEnv(n_agents=4))
    stats = best.evaluate_episodes(5, deterministic=True, seed=123)
    assert np.mean(stats.returns) == pytest.approx(evaluator.best_mean_return)
    assert evaluator.best_mean_return == pytest.approx(logged["results"].mean(axis=1).max())


@pytest.mark.parametrize("path", ["team.zip", "file"])
def test_save_refuses_a_zip_or_file_path(tmp_path, path):
    team = make_team()
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="saved as a folder|is a file"):
        team.save(str(tmp_path / path))
    assert not (tmp_path / "team.zip").exists()


def test_load_imports_only_sb3_deco_classes(tmp_path):
    team = make_team()
    team.save(str(tmp_path / "t"))
    meta = (tmp_path / "t" / "team.json").read_text().replace("sb3_deco.qdeco.qdeco:QDeco", "os:system")
    (tmp_path / "t" / "team.json").write_text(meta)
    with pytest.raises(ValueError, match=r"os:system is not one of sb3_deco's algorithm classes"):
        DecoTeam.load(str(tmp_path / "t"), env=lambda: TinyTeamEnv(n_agents=4))


def test_safe_load_unpickles_nothing(tmp_path):
    import base64
    import json as json_
    import zipfile

    import cloudpickle

    team = DecoTeam(QDeco, lambda: TinyTeamEnv(n_agents=4), nx.cycle_graph(4), n_envs=2, n_steps=8, seed=0)
    team.learn(32)
    team.save(str(tmp_path / "t"))
    loaded = DecoTeam.load(str(tmp_path / "t"), env=lambda: TinyTeamEnv(n_agents=4), safe=True)
    obs = {a: np.array([0.3, -0.2], dtype=np.float32) for a in team.agents}
    assert team.predict(obs, deterministic=True)[0] == loaded.predict(obs, deterministic=True)[0]
    loaded.learn(32, reset_num_timesteps=False)  # and it trains on
    assert loaded.num_timesteps == 64

    # A zip carrying a pickle that would run code: the safe load refuses it by name and runs nothing.
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    file = tmp_path / "t" / "agent_2.zip"
    with zipfile.ZipFile(file) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    data = json_.loads(entries["data"])
    data["evil"] = {":type:": "x", ":serialized:": base64.b64encode(cloudpickle.dumps(Evil())).decode()}
    data["ep_info_buffer"] = data["evil"]  # rebuilt on load, so never unpickled either
    entries["data"] = json_.dumps(data).encode()
    with zipfile.ZipFile(file, "w") as archive:
        for name, blob in entries.items():
            archive.writestr(name, blob)
    with pytest.raises(ValueError, match=r"agent_2.zip holds pickled objects \['evil'\] that a safe load cannot"):
        DecoTeam.load(str(tmp_path / "t"), env=lambda: TinyTeamEnv(n_agents=4), safe=True)
    assert not marker.exists()


def test_safe_load_refuses_what_it_cannot_rebuild(tmp_path):
    team = make_team()  # a callable learning rate and a StepDecay are pickled objects
    team.save(str(tmp_path / "t"))
    with pytest.raises(ValueError, match=r"holds pickled objects \[.*'learning_rate'.*\].*safe=False"):
        DecoTeam.load(str(tmp_path / "t"), env=lambda: TinyTeamEnv(n_agents=4), safe=True)
