"""``DecoTeam.save`` is atomic: a crash at any step of a save, or a full disk, leaves the previous save as it was.

Also the load-side guards and messages: a folder mixing agents of two saves, a folder of another algorithm class,
a truncated agent zip.
"""

import builtins
import contextlib
import errno
import io
import os
import shutil
import warnings

import networkx as nx
import pytest
import torch as th

from sb3_deco import DecoTeam, QDeco, VDeco
from sb3_deco.common.team.persistence import team_folder
from tests.conftest import TinyTeamEnv
from tests.test_checkpoints import Crash, crash_at, small_team, tree_digest


def params(team):
    return {a: th.nn.utils.parameters_to_vector(m.policy.parameters()).detach().clone() for a, m in team.models.items()}


def load_quietly(path, env):
    """:return: the loaded team, and the warnings the load gave"""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        team = DecoTeam.load(path, env=env)
    return team, [str(w.message) for w in caught if issubclass(w.category, UserWarning)]


@pytest.fixture(scope="module")
def saved_twice(tmp_path_factory):
    """A team saved once (the previous save, kept as a template), then changed: what the crashed save writes."""
    team, env = small_team()
    template = tmp_path_factory.mktemp("template") / "team"
    team.save(str(template), include_replay=True)
    old = {"steps": team.num_timesteps, "params": params(team), "digest": tree_digest(template)}
    team.learn(16, reset_num_timesteps=False)
    return team, env, template, old


@pytest.mark.parametrize("kill", [False, True], ids=["interrupt", "kill"])
def test_a_crash_at_any_step_of_a_save_leaves_the_previous_save_or_the_new_one_whole(tmp_path, saved_twice, kill):
    team, env, template, old = saved_twice
    new = {"steps": team.num_timesteps, "params": params(team)}
    assert new["steps"] != old["steps"]
    shutil.copytree(template, tmp_path / "count" / "team")
    with crash_at(0) as counter:  # counts the steps of a save that does not crash
        team.save(str(tmp_path / "count" / "team"), include_replay=True)
    n_steps = counter[0]
    assert n_steps > 20
    seen, window = {}, 0
    for k in range(1, n_steps + 1):
        path = tmp_path / f"k{k}" / "team"
        shutil.copytree(template, path)
        with pytest.raises(Crash), crash_at(k, kill=kill):
            team.save(str(path), include_replay=True)
        folder = team_folder(str(path)) if path.exists() else None
        if not path.exists():
            # Only a kill between the two renames leaves the folder missing; the new save is then complete.
            assert kill, k
            window += 1
            with pytest.warns(UserWarning, match=r"killed between its two renames; loading its complete new save"):
                folder = team_folder(str(path))
        digest = tree_digest(folder)
        if digest not in seen:  # a byte-identical save loads the same: load each distinct one once
            loaded, warned = load_quietly(str(path), env)
            assert bool(warned) == (not path.exists()), (k, warned)
            # Byte for byte the previous save, or else the new one; either is whole: every zip at one step count.
            want = old if digest == old["digest"] else new
            assert {m.num_timesteps for m in loaded.models.values()} == {loaded.num_timesteps} == {want["steps"]}, k
            # Saved and loaded parameters are the same bytes: exact equality holds.
            assert all(th.equal(p, want["params"][a]) for a, p in params(loaded).items()), k
            seen[digest] = "old" if want is old else "new"
        if not kill and digest == old["digest"]:  # an interrupted save cleans up after itself
            assert os.listdir(path.parent) == ["team"], k
        # The next save finishes or clears what the crash left: one folder, the new save.
        team.save(str(path), include_replay=True)
        assert os.listdir(path.parent) == ["team"], k
    # A crash before the swap keeps the old save, one after it the new.
    assert sorted(set(seen.values())) == ["new", "old"]
    assert (window > 0) == kill


def test_a_first_save_killed_leaves_no_folder_and_says_so(tmp_path):
    team, _ = small_team()
    with pytest.raises(Crash), crash_at(6, kill=True):  # in the middle of writing the new folder
        team.save(str(tmp_path / "team"))
    assert not (tmp_path / "team").exists()
    with pytest.raises(FileNotFoundError, match=r"the first save into it was killed before it was complete"):
        DecoTeam.load(str(tmp_path / "team"), env=lambda: TinyTeamEnv(n_agents=2))
    team.save(str(tmp_path / "team"))
    assert os.listdir(tmp_path) == ["team"]


@contextlib.contextmanager
def disk_full_after(budget):
    """Files opened for writing fail with ENOSPC once ``budget`` bytes were written in all; yields the count."""
    written = [0]
    real_open = io.open

    class Full:
        # Buffered files (SB3 accepts only those), which count what is written into them.
        def write(self, data):
            if written[0] + len(data) > budget:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            written[0] += len(data)
            return super().write(data)

    class FullWriter(Full, io.BufferedWriter):
        pass

    class FullRandom(Full, io.BufferedRandom):
        pass

    def open_(file, mode="r", *args, **kwargs):
        if not any(c in mode for c in "wax+"):
            return real_open(file, mode, *args, **kwargs)
        raw = io.FileIO(file, mode.replace("b", "").replace("t", ""))
        buffered = (FullRandom if "+" in mode else FullWriter)(raw)
        return buffered if "b" in mode else io.TextIOWrapper(buffered, encoding=kwargs.get("encoding") or "utf-8")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(io, "open", open_)
        mp.setattr(builtins, "open", open_)
        yield written


@pytest.mark.parametrize("fraction", [0.0, 0.3, 0.7, 0.99])
def test_a_full_disk_leaves_the_previous_save_and_says_so_on_one_line(tmp_path, saved_twice, fraction):
    team, env, template, old = saved_twice
    with disk_full_after(float("inf")) as written:
        team.save(str(tmp_path / "count"), include_replay=True)
    path = tmp_path / "disk" / "team"
    shutil.copytree(template, path)
    with pytest.raises(OSError) as info, disk_full_after(int(fraction * written[0])):
        team.save(str(path), include_replay=True)
    assert tree_digest(path) == old["digest"]
    loaded, _ = load_quietly(str(path), env)
    assert loaded.num_timesteps == old["steps"]
    assert all(th.equal(p, old["params"][a]) for a, p in params(loaded).items())
    assert os.listdir(path.parent) == ["team"]  # the partial new save was removed
    message = str(info.value)
    assert info.value.errno == errno.ENOSPC and "\n" not in message
    assert f"saving into {str(path)!r} failed (No space left on device)" in message


@pytest.mark.parametrize("content", ["notes", "checkpoint", "team and notes", "team and folder"])
def test_a_save_refuses_a_folder_holding_other_files_before_writing(tmp_path, content):
    team, _ = small_team()
    path = tmp_path / "out"
    if content.startswith("team"):
        team.save(str(path))
    path.mkdir(exist_ok=True)
    if content == "checkpoint":
        (path / "LATEST").write_text("v000000000016")
    elif content.endswith("folder"):
        (path / "logs").mkdir()
    else:
        (path / "notes.txt").write_text("mine")
    before = {p: p.read_bytes() if p.is_file() else None for p in tmp_path.rglob("*")}
    message = r"out' (is a checkpoint folder|is not empty and not a saved team|holds \['(notes.txt|logs)'\] besides)"
    with pytest.raises(ValueError, match=message + r".*a save replaces"):
        team.save(str(path))
    assert {p: p.read_bytes() if p.is_file() else None for p in tmp_path.rglob("*")} == before


def test_a_save_into_an_empty_folder_or_over_a_save_of_more_agents_replaces_it(tmp_path):
    team, env = small_team()
    (tmp_path / "empty").mkdir()
    team.save(str(tmp_path / "empty"))
    assert DecoTeam.load(str(tmp_path / "empty"), env=env).num_timesteps == team.num_timesteps
    big = DecoTeam(QDeco, lambda: TinyTeamEnv(n_agents=3), nx.path_graph(3), n_steps=8, batch_size=8, seed=0)
    big.save(str(tmp_path / "t"))
    team.save(str(tmp_path / "t"))
    assert sorted(os.listdir(tmp_path / "t")) == ["agent_0.rng.pt", "agent_0.zip", "agent_1.rng.pt", "agent_1.zip"] + [
        "team.json"
    ]


def test_a_folder_mixing_two_saves_is_refused_naming_the_agents(tmp_path):
    # What an in-place save cut short left (the library's earlier save): agent_1's zip is a step behind.
    team, env = small_team()
    team.save(str(tmp_path / "before"))
    team.learn(16, reset_num_timesteps=False)
    team.save(str(tmp_path / "mixed"))
    shutil.copy(tmp_path / "before" / "agent_1.zip", tmp_path / "mixed" / "agent_1.zip")
    with pytest.raises(ValueError, match=r"mixes saves: team.json is at 32 steps but \{'agent_1': 16\}") as info:
        DecoTeam.load(str(tmp_path / "mixed"), env=env)
    assert "\n" not in str(info.value)


def test_loading_with_another_algo_class_names_both_classes(tmp_path):
    team, env = small_team()
    team.save(str(tmp_path / "t"))
    message = r"'.*t' holds a QDeco team \(sb3_deco.qdeco.qdeco:QDeco\), but algo_class=VDeco was passed: leave algo"
    with pytest.raises(ValueError, match=message) as info:
        DecoTeam.load(str(tmp_path / "t"), env=env, algo_class=VDeco)
    assert "corrupted" not in str(info.value)


@pytest.mark.parametrize("cut", [0.5, 0.99])
def test_a_truncated_model_zip_is_named_on_one_line(tmp_path, cut):
    team, _ = small_team()
    team.save(str(tmp_path / "t"))
    data = (tmp_path / "t" / "agent_0.zip").read_bytes()
    (tmp_path / "cut.zip").write_bytes(data[: int(cut * len(data))])
    with pytest.raises(ValueError, match=r"cut.zip is not a complete SB3 model zip: .*; restore the file") as info:
        QDeco.load(str(tmp_path / "cut.zip"))
    assert "\n" not in str(info.value)
