"""``sb3-deco evaluate``, ``render`` and ``plot``: what a run folder's team does, and its learning curves."""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
from collections.abc import Sequence
from typing import Any

import numpy as np

from sb3_deco.cli_checks import CLIError, check_animation_path, check_figure_path, env_short_name, parse_kwargs
from sb3_deco.cli_setup import ENVS, MONITOR_FILE, find_run, load_run_team, one_line
from sb3_deco.common.team.evaluation import random_policy, run_episodes


def cmd_evaluate(args: argparse.Namespace) -> dict[str, Any]:
    overrides = parse_kwargs(args.env_kwargs, "--env-kwargs")
    try:
        team, make_env, _ = load_run_team(args.path, env_kwargs=overrides)
    except (TypeError, ValueError) as exc:
        if not overrides:
            raise
        # e.g. CityLearn trained on split=train, evaluated on the held-out split=eval
        raise CLIError(f"argument --env-kwargs: the run's env refused {overrides} ({one_line(exc)})") from exc
    stats = team.evaluate_episodes(args.episodes, deterministic=not args.stochastic, seed=args.seed)
    env = make_env()
    baseline = run_episodes(env, random_policy(env, seed=args.seed), args.episodes, args.seed, team_agents=team.agents)
    diff = np.asarray(stats.returns) - np.asarray(baseline.returns)
    result: dict[str, Any] = {
        "episodes": args.episodes,
        "seed": args.seed,
        "deterministic": not args.stochastic,
        "env_kwargs": overrides,
        "team_return": _mean_std(stats.returns),
        "random_return": _mean_std(baseline.returns),
        "paired_gain_vs_random": {"mean": float(diff.mean()), "se": float(diff.std(ddof=1) / np.sqrt(len(diff)))},
    }
    if any(stats.scores):
        result["score"] = _mean_std(stats.scores)
    for key, values in stats.info_final.items():
        result[f"{key} (last step)"] = _mean_std(values)
    for key, values in stats.info_sums.items():
        result[f"{key} (per episode)"] = _mean_std(values)
    print(f"{team.algo_class.__name__} team, {args.episodes} episodes from reset seed {args.seed}")
    for key, value in result.items():
        if isinstance(value, dict) and "std" in value:
            print(f"  {key:<32} {value['mean']:9.3f} ± {value['std']:.3f} (std)")
    gain = result["paired_gain_vs_random"]
    print(f"  {'gain vs uniform random (paired)':<32} {gain['mean']:+9.3f} ± {gain['se']:.3f} (SE)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return result


def _mean_std(values: Sequence[float] | np.ndarray) -> dict[str, float]:
    arr = np.asarray(values, dtype=float)
    return {"mean": float(arr.mean()), "std": float(arr.std())}


def cmd_render(args: argparse.Namespace) -> str:
    from PIL import Image

    check_animation_path(args.out)
    team, make_env, _ = load_run_team(args.path, render_mode="rgb_array")
    env = make_env()
    obs, _ = env.reset(seed=args.seed)
    frames = [env.render()]
    for _ in range(args.max_steps):
        actions, _ = team.predict(obs, deterministic=not args.stochastic, partial=True)
        obs, _, terms, truncs, _ = env.step(actions)
        frames.append(env.render())
        if not env.agents or all(terms.get(a, False) or truncs.get(a, False) for a in actions):
            break
    env.close()
    if frames[0] is None or not isinstance(frames[0], np.ndarray):
        raise CLIError("the env returned no rgb_array frame: it needs render_mode='rgb_array' support")
    images = [Image.fromarray(np.asarray(frame, dtype=np.uint8)) for frame in frames]
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    images[0].save(args.out, save_all=True, append_images=images[1:], duration=int(1000 / args.fps), loop=0)
    print(f"wrote {args.out}: {len(images)} frames of {images[0].size[0]}x{images[0].size[1]}")
    return args.out


def read_monitor(path: str) -> np.ndarray:
    """:return: ``(episodes, 2)`` the cumulative joint steps at each episode's end and its team return"""
    with open(path) as f:
        rows = [row for row in csv.reader(line for line in f if not line.startswith("#"))]
    header, data = rows[0], rows[1:]
    r, length = header.index("r"), header.index("l")
    returns = np.array([float(row[r]) for row in data])
    lengths = np.array([float(row[length]) for row in data])
    # Episodes of all env copies interleave; their lengths add up to the joint steps taken.
    return np.stack([np.cumsum(lengths), returns], axis=1) if len(data) else np.zeros((0, 2))


def run_group(folder: str) -> tuple[str, str, str]:
    """
    :param folder: the folder of a run's monitor CSV
    :return: the run's group (its algorithm, env and env keywords, from the run's ``config.yml``), the group's label
        and its env keywords as text; a folder without a config is grouped by its name without the ``_<n>``
    """
    try:
        _, config = find_run(folder)
    except CLIError:
        name = re.sub(r"_\d+$", "", os.path.basename(folder))
        return f"folder {name}", name, ""
    algo, env, kwargs = config.get("algo"), str(config.get("env")), config.get("env_kwargs") or {}
    env_name = next((name for name, spec in ENVS.items() if spec == env), None) or env_short_name(env)
    detail = " ".join(f"{k}={v}" for k, v in sorted(kwargs.items()))
    return json.dumps([algo, env, kwargs], sort_keys=True, default=str), f"{algo} on {env_name}", detail


def cmd_plot(args: argparse.Namespace) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    check_figure_path(args.out)
    groups: dict[str, list[np.ndarray]] = {}
    labels: dict[str, tuple[str, str]] = {}
    for folder in args.logdirs:
        monitors = [os.path.join(d, MONITOR_FILE) for d, _, files in os.walk(folder) if MONITOR_FILE in files]
        if not monitors:
            raise CLIError(f"argument logdirs: no {MONITOR_FILE} under {folder!r}; pass run folders of sb3-deco train")
        for monitor in sorted(monitors):
            key, label, detail = run_group(os.path.dirname(os.path.abspath(monitor)))
            groups.setdefault(key, []).append(read_monitor(monitor))
            labels[key] = (label, detail)
    names = {}
    for key, (label, detail) in labels.items():
        # Groups that share a label (same algorithm and env, other env keywords) are told apart by their keywords.
        clash = sum(other == label for other, _ in labels.values()) > 1
        names[key] = f"{label} {detail}" if clash and detail else label
    fig, ax = plt.subplots(figsize=(7, 4))
    for key, runs in sorted(groups.items(), key=lambda item: names[item[0]]):
        name = names[key]
        ends = [run[-1, 0] for run in runs if len(run)]
        if not ends:
            raise CLIError(f"argument logdirs: the runs of {name} have no finished episode yet")
        end = min(ends)
        grid = np.linspace(end / args.bins, end, args.bins)
        curves = []
        for run in runs:
            # Mean return of the episodes that ended in each bin.
            idx = np.minimum(np.searchsorted(grid, run[:, 0]), args.bins - 1)
            curves.append([run[idx == b, 1].mean() if (idx == b).any() else np.nan for b in range(args.bins)])
        arr = np.asarray(curves)
        mean = np.nanmean(arr, axis=0)
        ax.plot(grid, mean, label=f"{name} ({len(runs)} run{'s' if len(runs) > 1 else ''})")
        if len(runs) > 1:
            std = np.nanstd(arr, axis=0)
            ax.fill_between(grid, mean - std, mean + std, alpha=0.2)
    ax.set_xlabel("joint env steps")
    ax.set_ylabel("team return (training episodes)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}: {len(groups)} curve(s) from {sum(len(r) for r in groups.values())} run(s)")
    return args.out
