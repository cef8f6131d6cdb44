"""The documentation: its code runs, its links resolve, and every command the README shows is run somewhere."""

import importlib.util
import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("check_links", ROOT / "docs" / "check_links.py")
check_links = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(check_links)
README = ROOT / "README.md"
DOCS = ROOT / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md") if "_build" not in p.parts)

# Each command the README shows, and what runs it: a test here, or the CI script.
README_COMMANDS = {
    "make demo": "tests/test_docs.py::test_the_demo_runs_on_a_tiny_budget (slow), run by .ci/run",
    "make test": ".ci/run",
    "make docs": ".ci/run, and tests/test_docs.py::test_the_docs_build_without_warnings (slow)",
    "make tables": "tests/test_tables.py runs its script, examples/make_tables.py (--check, and on a copy)",
}


def blocks(path: Path, language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", path.read_text(), re.S)


def run_snippet(code: str, where: Path, replacements: dict[str, str]) -> dict:
    for old, new in replacements.items():
        assert old in code, f"{where.name}: the snippet no longer contains {old!r}; update this test"
        code = code.replace(old, new)
    namespace: dict = {}
    exec(compile(code, str(where), "exec"), namespace)
    return namespace


def commands(path: Path) -> list[str]:
    """The commands a page shows: its bash blocks' lines (continuations joined, comments dropped), and inline code
    that starts like a command (``make ...``, ``python ...``, ``.venv/bin/...``, ``pip ...``, ``torchrun ...``)."""
    text = path.read_text()
    found = []
    for block in blocks(path, "bash"):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("#", 1)[0].strip()
            if line:
                found.append(" ".join(line.split()))
    found += re.findall(r"(?<!`)`((?:make|python|\.venv/bin/\S+|pip|torchrun|sb3-deco) [^`]*)`", text)
    return found


def test_every_readme_command_is_run_by_a_test_or_ci():
    shown = commands(README)
    assert shown, "the README shows no commands"
    unknown = sorted(set(shown) - set(README_COMMANDS))
    assert not unknown, f"README commands that no test or CI step runs: {unknown}; add one, or drop the command"
    makefile = (ROOT / "Makefile").read_text()
    for command in shown:
        target = command.split()[1]
        assert re.search(rf"^{target}:", makefile, re.M), f"the Makefile has no {target!r} target for {command!r}"
    assert "make test" in (ROOT / ".ci" / "run").read_text()


def test_readme_is_short_and_cites_nothing_outside_the_repository():
    text = README.read_text()
    assert len(text.splitlines()) <= 200
    for page in [README, *PAGES]:
        body = page.read_text()
        for pattern in (r"DESIGN\.md", r"\bissue \d+", r"\.\./shared", r"NOTES\.md"):
            assert not re.search(pattern, body), f"{page.relative_to(ROOT)} mentions {pattern}"


def test_relative_links_and_images_exist():
    for page in [README, ROOT / "NOTES.md", *PAGES]:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            path = (page.parent / target.split("#", 1)[0]).resolve()
            assert path.exists(), f"{page.relative_to(ROOT)} links to {target}, which does not exist"


def test_getting_started_shows_the_readme_quick_start():
    # tests/test_readme.py runs the README's; the docs show the same code, so it is tested too.
    readme_code = blocks(README, "python")[0]
    assert readme_code in blocks(DOCS / "getting_started.md", "python")


def test_the_linear_example_runs():
    code = next(b for b in blocks(DOCS / "guide" / "training.md", "python") if "online_linear_kwargs" in b)
    namespace = run_snippet(code, DOCS / "guide" / "training.md", {"team.learn(3000)": "team.learn(20)"})
    assert namespace["team"].num_timesteps == 20


def test_the_training_guide_and_callback_snippets_run(tmp_path, monkeypatch):
    # The guide's build / learn / predict / save / load / evaluate snippets, then the callbacks and the resume of
    # the command-line page, on one tiny team (1 env copy: one rollout is 128 joint steps).
    monkeypatch.chdir(tmp_path)
    guide = [b for b in blocks(DOCS / "guide" / "training.md", "python") if "online_linear_kwargs" not in b]
    code = "\n".join(guide + blocks(DOCS / "guide" / "cli.md", "python"))
    namespace = run_snippet(
        "remaining = 128\n" + code,
        DOCS / "guide" / "training.md",
        {
            "n_envs=8": "n_envs=1",
            "total_timesteps=100_000": "total_timesteps=128",
            "n_episodes=100": "n_episodes=2",
            "save_freq=50_000": "save_freq=128",
            "eval_freq=50_000": "eval_freq=128",
            "n_eval_episodes=20": "n_eval_episodes=2",
            "team.learn(500_000,": "team.learn(256,",
        },
    )
    team = namespace["team"]
    assert team.num_timesteps == 256 + 128  # resumed from the last checkpoint, then 128 more joint steps
    assert set(namespace["actions"]) == set(team.agents)
    assert (tmp_path / "logs" / "run" / "best").is_dir() and (tmp_path / "logs" / "run" / "eval").is_dir()


def test_the_batched_env_snippet_runs():
    page = DOCS / "guide" / "batched_envs.md"
    code = next(b for b in blocks(page, "python") if "VectorSpread" in b)
    namespace = run_snippet(
        code, page, {"team.learn(100_000)": "team.learn(64)", "seed=0)": "seed=0, n_steps=8, batch_size=64)"}
    )
    assert namespace["team"].num_timesteps == 64 and namespace["team"].n_envs == 8


def test_the_batched_env_timing_snippet_runs(capsys):
    # The benchmarks page's measurement of bare stepping, on 20 steps instead of 1,500.
    page = DOCS / "benchmarks.md"
    code = next(b for b in blocks(page, "python") if "BatchedJointEnv" in b)
    run_snippet(code, page, {"range(1500)": "range(20)"})
    printed = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in printed] == ["JointVecEnv", "BatchedJointEnv"]
    assert all(line.endswith("copy-steps/s") for line in printed)


def test_the_distributed_snippet_runs_as_one_rank(tmp_path):
    # A job of one rank (the snippet's own process group, so in a process of its own) on a tiny budget.
    page = DOCS / "guide" / "distributed.md"
    code = next(b for b in blocks(page, "python") if "DistributedDecoTeam" in b)
    replacements = {"team.learn(100_000)": "team.learn(16)", "n_envs=8": "n_envs=1, n_steps=16, batch_size=16"}
    for old, new in replacements.items():
        assert old in code, f"{page.name}: the snippet no longer contains {old!r}; update this test"
        code = code.replace(old, new)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "RANK": "0", "WORLD_SIZE": "1", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    saved = tmp_path / "models" / "spread_distributed"
    assert (saved / "team.json").is_file()
    assert sorted(p.name for p in saved.glob("agent_*.zip")) == [f"agent_{i}.zip" for i in range(4)]


def test_the_link_checker_finds_missing_pages_and_anchors(tmp_path):
    (tmp_path / "api").mkdir()
    (tmp_path / "index.html").write_text(
        '<a href="api/team.html#sb3_deco.DecoTeam">ok</a>\n<a href="#top" id="top">self</a>\n'
        '<a href="https://example.org/x.html#nowhere">external, not fetched</a>\n<img src="missing.png">\n'
    )
    (tmp_path / "api" / "team.html").write_text(
        '<dt id="sb3_deco.common.team.team.DecoTeam"><span id="sb3_deco.DecoTeam"></span></dt>\n'
        '<a href="../index.html#top">back</a>\n<a href="../index.html#sb3_deco.DecoTeam">[docs]</a>\n'
    )
    problems = check_links.broken_links(tmp_path)
    assert problems == [
        "api/team.html:3: ../index.html#sb3_deco.DecoTeam (no anchor #sb3_deco.DecoTeam in index.html)",
        "index.html:4: missing.png (no file missing.png)",
    ]
    assert check_links.main([str(tmp_path)]) == 1
    (tmp_path / "missing.png").write_bytes(b"")
    (tmp_path / "api" / "team.html").write_text('<span id="sb3_deco.DecoTeam"></span>')
    assert check_links.main([str(tmp_path)]) == 0


@pytest.mark.slow
def test_the_demo_runs_on_a_tiny_budget(tmp_path):
    # `make demo` runs examples/train_spread.py; here with a tiny budget (the full demo takes 5–13 minutes on 2 cores).
    recipe = re.search(r"^demo:.*\n((?:\t.*\n)+)", (ROOT / "Makefile").read_text(), re.M)
    assert recipe and "examples/train_spread.py" in recipe.group(1)
    out = tmp_path / "spread"
    args = ["--timesteps", "256", "--n-envs", "2", "--eval-episodes", "2", "--out", str(out)]
    done = subprocess.run(
        [sys.executable, "examples/train_spread.py", *args], cwd=ROOT, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    summary = json.loads((out / "summary_qdeco.json").read_text())
    assert summary["timesteps"] == 256 and len(summary["estimator_r2"]) == 4
    assert (out / "learning_curve_qdeco.png").exists()


@pytest.mark.slow
def test_the_docs_build_without_warnings(tmp_path):
    # What `make docs` and CI run: Sphinx with warnings as errors.
    command = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", "docs", str(tmp_path)]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert (tmp_path / "index.html").exists() and (tmp_path / "api" / "team.html").exists()
    # ... and, as `make docs` checks next, every internal link and anchor resolves (the source pages' [docs] links)
    recipe = re.search(r"^docs:.*\n((?:\t.*\n)+)", (ROOT / "Makefile").read_text(), re.M)
    assert recipe and "docs/check_links.py docs/_build/html" in recipe.group(1)
    assert check_links.broken_links(tmp_path) == []
    # No value documented from this machine's install (a package folder) leaks into the pages.
    leaked = [p.name for p in tmp_path.rglob("*.html") if sys.prefix in p.read_text(encoding="utf-8")]
    assert not leaked, f"pages that show this machine's Python prefix {sys.prefix}: {leaked}"
