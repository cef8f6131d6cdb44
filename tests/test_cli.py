"""The ``sb3-deco`` command line on tiny budgets, and its checks of bad arguments."""

import ast
import json
import os
import re

import numpy as np
import pytest
import yaml
from PIL import Image

from sb3_deco.cli import main

TINY = ["--timesteps", "256", "--n-envs", "2", "-params", "n_steps:64", "batch_size:64", "--verbose", "0"]


@pytest.fixture(scope="module")
def spread_run(tmp_path_factory):
    logs = tmp_path_factory.mktemp("logs")
    args = ["train", "--algo", "vdeco", "--env", "spread", "-f", str(logs), *TINY]
    assert main([*args, "--eval-freq", "128", "--eval-episodes", "2", "--save-freq", "128"]) == 0
    return logs / "vdeco_spread_1"


def test_train_writes_a_run_folder(spread_run):
    assert sorted(os.listdir(spread_run)) == ["best", "checkpoints", "config.yml", "eval", "team", "team.monitor.csv"]
    assert (spread_run / "team" / "team.json").exists()


def test_evaluate_reports_spread_metrics_and_reproduces_the_best_score(spread_run, tmp_path, capsys):
    out = tmp_path / "eval.json"
    assert main(["evaluate", str(spread_run), "--episodes", "3", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    for key in ("team_return", "score", "occupied_landmarks (last step)", "collisions (per episode)"):
        assert key in result
    assert "gain vs uniform random (paired)" in capsys.readouterr().out
    # The evaluation callback's best team: `evaluate` on the same seeds gives its recorded score.
    best_dir = spread_run / "best"
    version = (best_dir / "LATEST").read_text()
    best = json.loads((best_dir / version / "best.json").read_text())
    args = ["evaluate", str(best_dir), "--episodes", str(best["n_eval_episodes"]), "--seed", str(best["eval_seed"])]
    assert main([*args, "--json", str(out)]) == 0
    assert json.loads(out.read_text())["team_return"]["mean"] == pytest.approx(best["mean_return"])


def test_render_writes_a_gif_of_the_episode(spread_run, tmp_path):
    gif = tmp_path / "episode.gif"
    assert main(["render", str(spread_run), "--out", str(gif), "--max-steps", "5"]) == 0
    image = Image.open(gif)
    assert image.n_frames >= 2 and image.size[0] > 100
    image.seek(1)
    assert np.asarray(image.convert("RGB")).std() > 0  # not a blank frame


def test_plot_draws_mean_and_spread_over_runs_of_one_name(spread_run, tmp_path, capsys):
    png = tmp_path / "curves.png"
    assert main(["plot", str(spread_run), str(spread_run), "--out", str(png), "--bins", "4"]) == 0
    assert Image.open(png).size[0] > 300
    assert "1 curve(s) from 2 run(s)" in capsys.readouterr().out


def test_train_on_the_random_mdp_with_a_graph_file(tmp_path):
    edges = tmp_path / "graph.txt"
    edges.write_text("\n".join(f"{i} {i + 1}" for i in range(9)))  # a path over the 10 agents
    args = ["train", "--algo", "qcentral", "--env", "random_mdp", "--graph", str(edges), "-f", str(tmp_path), *TINY]
    assert main(args) == 0
    assert (tmp_path / "qcentral_random_mdp_1" / "team" / "team.json").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--algo", "qdeko"], r"unknown algorithm 'qdeko': use one of \['qcentral'"),
        (
            ["--env", "sprad"],
            r"unknown env 'sprad': use one of "
            r"\['cacc', 'citylearn', 'credit_bed', 'factored_mdp', 'random_mdp', 'spread'\]",
        ),
        (["--graph", "rng"], r"unknown graph 'rng': use one of \['ring'"),
        (["-params", "n_step:64"], r"QDeco does not accept the hyperparameter\(s\) \['n_step'\]"),
    ],
)
def test_bad_names_are_refused_with_the_valid_ones(tmp_path, capsys, args, message):
    assert main(["train", "-f", str(tmp_path), "--timesteps", "64", *args]) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err


def test_a_yaml_key_the_algorithm_does_not_accept_is_named(tmp_path, capsys):
    hyper = tmp_path / "h.yml"
    hyper.write_text("vdeco:\n  n_envs: 2\n  estimator_lr: 0.1\n")
    args = ["train", "--algo", "vdeco", "--hyperparams", str(hyper), "-f", str(tmp_path), "--timesteps", "64"]
    assert main(args) == 2
    assert "VDeco does not accept the hyperparameter(s) ['estimator_lr']" in capsys.readouterr().err


def test_a_yaml_file_without_the_algorithms_entry_is_refused_not_read_as_no_settings(tmp_path, capsys):
    hyper = tmp_path / "h.yml"
    hyper.write_text("QDeco:\n  n_envs: 2\n")  # the class's name, not the CLI's
    logs = tmp_path / "logs"
    assert main(["train", "--hyperparams", str(hyper), "-f", str(logs), "--timesteps", "64"]) == 2
    err = capsys.readouterr().err
    assert f"{hyper} has no qdeco entry nor a default one; its entries: ['QDeco']" in err, err
    assert not logs.exists()
    hyper.write_text("default:\n  n_envs: 2\n")  # a default entry serves every algorithm
    assert main(["train", "--hyperparams", str(hyper), "-f", str(logs), "--timesteps", "64"]) == 0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--timesteps", "-5"], r"argument --timesteps: expected an integer >= 1, got '-5'"),
        (["--timesteps", "0"], r"argument --timesteps: expected an integer >= 1, got '0'"),
        (["--n-envs", "0"], r"argument --n-envs: expected an integer >= 1"),
        (["--env-kwargs", "Nagents:3"], r"argument --env-kwargs: .*unexpected keyword argument 'Nagents'.*accepts"),
        (["--env-kwargs", "N"], r"argument --env-kwargs: expected key:value"),
        (["-params", "learning_rate:abc"], r"argument -params: learning_rate='abc' is not a valid value; .*float"),
        (["-params", "n_steps:6.5"], r"argument -params: n_steps=6.5 is not a valid value; QDeco takes n_steps: int"),
        (["-params", "agent_index:2"], r"argument -params: QDeco does not accept the hyperparameter\(s\) \['agent_"),
        (["-params", "seed:3"], r"argument -params: seed is set with --seed, not as a hyperparameter"),
        (["-params", "n_envs:0"], r"argument -params: cannot build a QDeco team .*n_envs must be an integer >= 1"),
    ],
)
def test_bad_train_arguments_give_one_line_and_no_run_folder(tmp_path, capsys, args, message):
    logs = tmp_path / "logs"
    assert main(["train", "-f", str(logs), "--verbose", "0", *args]) == 2
    err = capsys.readouterr().err
    assert re.search(message, err), err
    assert err.startswith("sb3-deco train: error: argument ") and err.count("\n") == 1, err
    assert not logs.exists()  # not even the log folder


def test_the_valid_keys_offered_are_the_users_only(tmp_path, capsys):
    assert main(["train", "-f", str(tmp_path / "logs"), "-params", "n_step:64"]) == 2
    valid = set(ast.literal_eval(capsys.readouterr().err.split("valid keys: ")[1].strip()))
    assert {"n_steps", "learning_rate", "estimator_kwargs", "consensus", "team", "n_envs", "env_kwargs"} <= valid
    internal = {"agent_index", "joint_action_spaces", "state_space", "estimator_neighbours", "env", "_init_setup_model"}
    assert not valid & (internal | {"seed", "verbose", "tensorboard_log", "monitor_dir", "fixed_policies", "config"})


def test_a_valid_hyperparameter_of_each_kind_passes_the_checks():
    from sb3_deco import QDeco
    from sb3_deco.cli_checks import check_hyperparams, parse_kwargs
    from sb3_deco.common.team.team import DecoTeam

    items = ["learning_rate:1e-3", "clip_range:None", "normalize:True", "estimator_kwargs:{architecture: pooled}"]
    params = parse_kwargs([*items, "device:cpu", "n_envs:2", "critic_learning_rate:3", "policy:MlpPolicy"], "-params")
    assert params["learning_rate"] == 1e-3 and params["estimator_kwargs"] == {"architecture": "pooled"}
    check_hyperparams(QDeco, DecoTeam, params, lambda key: "-params")


def test_render_refuses_a_format_it_cannot_write_before_loading(spread_run, tmp_path, capsys):
    out = tmp_path / "ep.mp4"
    assert main(["render", str(spread_run), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert re.search(r"^sb3-deco render: error: argument --out: .*ep.mp4'; use a file name ending in .*'.gif'", err)
    assert err.count("\n") == 1 and not out.exists()
    assert main(["plot", str(spread_run), "--out", str(tmp_path / "c.mp4")]) == 2
    assert "argument --out: matplotlib cannot write" in capsys.readouterr().err


def fake_run(folder, algo, env, env_kwargs, returns):
    """A run folder as `train` writes it, as far as `plot` reads it: config.yml and the team monitor."""
    folder.mkdir(parents=True)
    (folder / "config.yml").write_text(yaml.safe_dump({"algo": algo, "env": env, "env_kwargs": env_kwargs}))
    rows = "".join(f"{r},5,{i}\n" for i, r in enumerate(returns))
    (folder / "team.monitor.csv").write_text('#{"t_start": 0}\nr,l,t\n' + rows)


def test_plot_never_averages_runs_of_different_envs(tmp_path, capsys):
    # Folders named as mpe2 factories' runs once were: the config, not the name, tells the envs apart.
    fake_run(tmp_path / "qdeco_parallel_env_1", "qdeco", "mpe2.simple_speaker_listener_v4:parallel_env", {}, [1, 2])
    fake_run(tmp_path / "qdeco_parallel_env_2", "qdeco", "mpe2.simple_reference_v3:parallel_env", {}, [3, 4])
    fake_run(tmp_path / "qdeco_simple_reference_v3_1", "qdeco", "mpe2.simple_reference_v3:parallel_env", {}, [5, 6])
    fake_run(tmp_path / "other" / "qdeco_spread_1", "qdeco", "sb3_deco_envs.spread:parallel_env", {"N": 3}, [1, 1])
    fake_run(tmp_path / "other" / "qdeco_spread_2", "qdeco", "sb3_deco_envs.spread:parallel_env", {"N": 4}, [1, 1])
    fake_run(tmp_path / "other" / "vdeco_spread_1", "vdeco", "sb3_deco_envs.spread:parallel_env", {"N": 3}, [1, 1])
    png = tmp_path / "curves.png"
    assert main(["plot", str(tmp_path), "--out", str(png), "--bins", "2"]) == 0
    assert "5 curve(s) from 6 run(s)" in capsys.readouterr().out


def test_run_folders_are_named_after_the_env_module(tmp_path):
    from sb3_deco.cli_checks import env_short_name

    assert env_short_name("mpe2.simple_reference_v3:parallel_env") == "simple_reference_v3"
    assert env_short_name("mpe2.simple_speaker_listener_v4:parallel_env") == "simple_speaker_listener_v4"
    assert env_short_name("mypkg.envs:make_grid") == "envs_make_grid"
    args = ["train", "--algo", "qindependent", "--env", "mpe2.simple_reference_v3:parallel_env", "-f", str(tmp_path)]
    assert main([*args, "--timesteps", "32", "--n-envs", "1", "-params", "n_steps:32", "batch_size:32"]) == 0
    assert os.listdir(tmp_path) == ["qindependent_simple_reference_v3_1"]


def test_envs_are_found_by_their_entry_points_and_a_renamed_module_still_resolves():
    import sb3_deco_envs.spread
    from sb3_deco.cli import resolve_env
    from sb3_deco.env_registry import registered_envs

    assert registered_envs()["spread"] == "sb3_deco_envs.spread:parallel_env"
    # A run configured before the test beds' package was renamed names the old module.
    spec, factory = resolve_env("envs.spread:parallel_env")
    assert spec == "sb3_deco_envs.spread:parallel_env" and factory is sb3_deco_envs.spread.parallel_env


@pytest.mark.parametrize(
    ("params", "message"),
    [
        (["gamma:1.5"], r"argument -params: gamma must be a number in \(0, 1\], got 1.5$"),
        (["learning_rate:-0.1"], r"argument -params: learning_rate must be a number >= 0, got -0.1$"),
        (["clip_range:-1"], r"argument -params: clip_range must be a number > 0, got -1$"),
        (["batch_size:0"], r"argument -params: batch_size must be an integer >= 1, got 0$"),
        (["n_steps:0"], r"argument -params: n_steps must be an integer >= 1, got 0$"),
        (
            ["team:{env_workers: -1}"],
            r"argument -params: cannot build a QDeco team .*env_workers must be an integer >= 0",
        ),
    ],
)
def test_out_of_range_hyperparameters_are_refused_before_the_run_folder(tmp_path, capsys, params, message):
    logs = tmp_path / "logs"
    assert main(["train", "-f", str(logs), "--timesteps", "64", "-params", *params]) == 2
    err = capsys.readouterr().err.strip()
    assert re.search(message, err) and "\n" not in err, err
    assert not logs.exists()


def test_out_of_range_yaml_hyperparameters_name_the_file(tmp_path, capsys):
    hyper = tmp_path / "h.yml"
    hyper.write_text("qdeco:\n  n_envs: 2\n  gae_lambda: 1.2\n")
    assert main(["train", "--hyperparams", str(hyper), "-f", str(tmp_path / "logs"), "--timesteps", "64"]) == 2
    err = capsys.readouterr().err
    assert re.search(
        rf"argument --hyperparams \({re.escape(str(hyper))}\): gae_lambda must be a number in \[0, 1\]", err
    )
    assert not (tmp_path / "logs").exists()


#: A module beside the user (in the working folder): envs without render_mode, with a graph, and one that is
#: interrupted (Ctrl-C) once at its 40th step.
LOCAL_MODULE = """
import networkx as nx
from tests.conftest import TinyTeamEnv

INTERRUPT = [40]


class GraphEnv(TinyTeamEnv):
    graph = nx.Graph([("agent_0", "agent_2"), ("agent_2", "agent_1")])


class InterruptedEnv(TinyTeamEnv):
    steps = 0

    def step(self, actions):
        InterruptedEnv.steps += 1
        if INTERRUPT and InterruptedEnv.steps == INTERRUPT[0]:
            INTERRUPT.clear()
            raise KeyboardInterrupt
        return super().step(actions)


def plain(n_agents=3):
    return TinyTeamEnv(n_agents=n_agents)


def with_graph():
    return GraphEnv()


def interrupted():
    return InterruptedEnv()


def star(env):
    return nx.star_graph(len(env.possible_agents) - 1)


def directed(env):
    return nx.DiGraph(nx.path_graph(len(env.possible_agents)))
"""
SMALL_RUN = ["--timesteps", "64", "--n-envs", "1", "-params", "n_steps:16", "batch_size:16", "--verbose", "0"]


@pytest.fixture
def local_module(tmp_path, monkeypatch):
    """:return: the name of a fresh module in the working folder (not on the path until the CLI puts it there)"""
    import sys

    name = "user_envs_" + re.sub(r"\W", "_", tmp_path.name)  # one per test: no module cached from another
    (tmp_path / f"{name}.py").write_text(LOCAL_MODULE)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    yield name
    sys.modules.pop(name, None)


def test_an_env_module_in_the_working_folder_is_found_and_render_needs_render_mode(local_module, capsys):
    assert main(["train", "--env", f"{local_module}:plain", "-f", "logs", *SMALL_RUN]) == 0
    run = os.path.join("logs", f"qdeco_{local_module}_plain_1")
    assert os.path.exists(os.path.join(run, "team", "team.json"))
    assert main(["render", run, "--out", "ep.gif"]) == 2
    err = capsys.readouterr().err
    assert re.search(
        rf"^sb3-deco render: error: the env factory {local_module}:plain has no render_mode parameter", err
    )
    assert err.count("\n") == 1 and not os.path.exists("ep.gif")


def test_graph_env_and_a_graph_function_pick_the_graph(local_module, capsys):
    assert main(["train", "--env", f"{local_module}:with_graph", "--graph", "env", "-f", "logs", *SMALL_RUN]) == 0
    config = yaml.safe_load(open(os.path.join("logs", f"qdeco_{local_module}_with_graph_1", "config.yml")))
    assert sorted(map(sorted, config["graph_edges"])) == [["agent_0", "agent_2"], ["agent_1", "agent_2"]]
    assert (
        main(["train", "--env", f"{local_module}:plain", "--graph", f"{local_module}:star", "-f", "g", *SMALL_RUN]) == 0
    )
    config = yaml.safe_load(open(os.path.join("g", f"qdeco_{local_module}_plain_1", "config.yml")))
    assert sorted(map(sorted, config["graph_edges"])) == [["agent_0", "agent_1"], ["agent_0", "agent_2"]]
    refused = [
        ("env", r"argument --graph: env has no graph of its own \(TinyTeamEnv"),
        (f"{local_module}:directed", r"argument --graph: .*got a DiGraph.*G.to_undirected\(\)"),
    ]
    for graph, message in refused:
        assert main(["train", "--env", f"{local_module}:plain", "--graph", graph, "-f", "refused", *SMALL_RUN]) == 2
        err = capsys.readouterr().err
        assert re.search(message, err) and err.count("\n") == 1, err
    assert not os.path.exists("refused")


def test_ctrl_c_saves_says_how_to_resume_and_resume_continues_the_step_count(local_module, capsys):
    args = ["train", "--env", f"{local_module}:interrupted", "-f", "logs", "--save-freq", "1000", *SMALL_RUN]
    assert main([*args, "--timesteps", "96"]) == 130  # the last --timesteps counts
    run = os.path.join("logs", f"qdeco_{local_module}_interrupted_1")
    err = capsys.readouterr().err
    assert re.fullmatch(
        rf"sb3-deco train: interrupted at (\d+) joint steps; saved \S+checkpoints\S+; resume with: "
        rf"sb3-deco resume {re.escape(run)}\n",
        err,
    ), err
    steps = int(re.search(r"at (\d+) joint", err).group(1))
    assert 32 <= steps < 96 and not os.path.exists(os.path.join(run, "team"))
    assert main(["resume", run, "--verbose", "0"]) == 0
    saved = json.load(open(os.path.join(run, "team", "team.json")))
    assert saved["num_timesteps"] == steps + 64  # continued from the checkpoint's count to the run's 96, whole rollouts
    monitor = open(os.path.join(run, "team.monitor.csv")).read().splitlines()
    assert sum(line.startswith("r,") for line in monitor) == 1  # one CSV, appended to
    assert main(["resume", run]) == 2
    err = capsys.readouterr().err
    assert re.search(r"resume: error: argument --timesteps: .* has trained \d+ of its 96 .*pass a larger total", err)


def test_sumo_copies_get_their_worker_processes_and_the_road_network_graph(tmp_path):
    sumo = pytest.importorskip("sb3_deco_envs.sumo", reason="needs sumo-rl and SUMO: pip install sb3_deco[sumo]")
    args = ["train", "--env", "sb3_deco_envs.sumo:grid4x4", "--n-envs", "2", "--graph", "env", "-f", str(tmp_path)]
    env_kwargs = ["--env-kwargs", "num_seconds:10", "sumo_warnings:False"]  # episodes of 2 steps
    assert main([*args, *env_kwargs, "--timesteps", "4", "-params", "n_steps:2", "batch_size:4", "--verbose", "0"]) == 0
    config = yaml.safe_load((tmp_path / "qdeco_sumo_grid4x4_1" / "config.yml").read_text())
    assert config["hyperparams"]["team"]["env_workers"] == sumo.copies_kwargs(2)["env_workers"]
    assert len(config["graph_edges"]) == 24  # the 4x4 grid's signal graph: 2 * 4 * 3 streets between signals


def test_too_few_sumo_workers_are_refused_before_the_run_folder(tmp_path, capsys):
    sumo = pytest.importorskip("sb3_deco_envs.sumo", reason="needs sumo-rl and SUMO: pip install sb3_deco[sumo]")
    if not sumo.copies_kwargs(2)["env_workers"]:
        pytest.skip("TraCI steps every copy in one process")
    args = ["train", "--env", "sb3_deco_envs.sumo:grid4x4", "--n-envs", "2", "-params", "team:{env_workers: 1}"]
    assert main([*args, "-f", str(tmp_path / "logs")]) == 2
    err = capsys.readouterr().err
    assert re.search(r"argument -params: env_workers=1 is too few for 2 copies .*needs 2 worker processes", err), err
    assert err.count("\n") == 1 and not (tmp_path / "logs").exists()


def test_tune_searches_writes_train_hyperparams_and_resumes_from_its_storage(tmp_path, capsys):
    out, storage = tmp_path / "best.yml", tmp_path / "search.db"
    search = ["tune", "--algo", "qdeco", "--env", "spread", "--env-kwargs", "N:2", "max_cycles:5", "--n-envs", "2"]
    search += ["-params", "n_steps:8", "batch_size:16", "--timesteps", "32", "--seeds", "1", "--evaluations", "2"]
    search += ["--eval-episodes", "1", "--storage", str(storage), "--out", str(out), "--verbose", "0"]
    assert main([*search, "--trials", "2"]) == 0
    assert "best of 2 finished trials" in capsys.readouterr().out
    best = yaml.safe_load(out.read_text())["qdeco"]
    assert best["env_kwargs"] == {"N": 2, "max_cycles": 5} and best["n_steps"] == 8
    assert {"learning_rate", "estimator_learning_rate", "consensus"} <= set(best)
    assert main([*search, "--trials", "1"]) == 0  # the same storage: one more trial, three in the study
    assert "(3 in study 'qdeco_spread')" in capsys.readouterr().out
    best = yaml.safe_load(out.read_text())["qdeco"]  # the best of the three now
    logs = tmp_path / "logs"
    assert main(["train", "--env", "spread", "--hyperparams", str(out), "--timesteps", "16", "-f", str(logs)]) == 0
    config = yaml.safe_load((logs / "qdeco_spread_1" / "config.yml").read_text())
    assert config["hyperparams"]["learning_rate"] == best["learning_rate"]


@pytest.mark.parametrize(
    ("extra", "message"),
    [(["--trials", "0"], "n_trials must be an integer >= 1"), (["--out", "no/such/folder/best.yml"], "does not exist")],
)
def test_tune_refuses_bad_settings_before_any_trial(tmp_path, monkeypatch, capsys, extra, message):
    monkeypatch.chdir(tmp_path)
    assert main(["tune", "--env", "spread", "--timesteps", "32", "--storage", "s.db", *extra]) == 2
    assert message in capsys.readouterr().err
    assert not os.path.exists("s.db")
