"""The ``sb3-deco`` command line on tiny budgets (issue 11)."""

import json
import os
import re

import numpy as np
import pytest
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
        (["--env", "sprad"], r"unknown env 'sprad': use one of \['random_mdp', 'spread'\]"),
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
