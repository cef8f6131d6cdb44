"""Study scripts end to end, at tiny budgets: train, evaluate, read the runs back, and write their table, JSON and
figure (the CACC platoon in about a second per run, SUMO's grid4x4 on 20 s episodes, the thread study on one
rollout of the batched Spread)."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(name: str, *args: str) -> subprocess.CompletedProcess:
    """:return: the finished run of ``examples/<name>`` with ``args``, its output captured"""
    return subprocess.run(
        [sys.executable, os.path.join(ROOT, "examples", name), *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )


def run_script(name: str, *args: str) -> str:
    """:return: the script's standard output; fails the test with its error output if it exits with an error"""
    done = run(name, *args)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


@pytest.mark.scripts
def test_cacc_study_trains_reports_and_reads_back(tmp_path):
    out = str(tmp_path)
    common = ["--budget", "256", "--seeds", "0", "--scenarios", "catchup", "--n-envs", "2", "--eval-episodes", "2"]
    printed = run_script("cacc_study.py", *common, "--variants", "qdeco", "vindependent", "--out", out)
    assert "Q-Deco" in printed and "V-Independent" in printed
    result = json.loads(open(os.path.join(out, "cacc_study.json")).read())
    labels = [row["label"] for row in result["summary"]["catchup"]["variants"]]
    assert labels == ["Q-Deco", "V-Independent"]
    assert os.path.getsize(os.path.join(out, "cacc_study.png")) > 10_000
    # The own-direction R² of the saved teams: Q-Deco's, per vehicle; V-Independent has no estimate to score.
    measured = str(tmp_path / "own")
    printed = run_script("cacc_own_direction.py", "--runs", os.path.join(out, "runs"), "--n-steps", "14", "--out",
                         measured)  # fmt: skip
    assert "Q-Deco" in printed and "V-Independent" not in printed
    own = json.loads(open(os.path.join(measured, "cacc_own_direction.json")).read())
    assert [(r["variant"], r["seed"]) for r in own["runs"]] == [("qdeco", 0)]
    scores = own["runs"][0]["per_agent"]
    finite = sorted(v for v in scores.values() if math.isfinite(v))  # NaN: the draws did not move r̄
    assert len(scores) == 8 and finite and all(v <= 1 for v in finite)
    assert own["runs"][0]["min"] == finite[0] <= own["runs"][0]["median"] <= finite[-1]
    assert os.path.getsize(os.path.join(measured, "cacc_own_direction.png")) > 10_000
    record = os.path.join(out, "runs", "catchup_qdeco_seed0", "record.json")
    before = os.path.getmtime(record)
    # The report reads the saved runs back: nothing is trained again, the figures are the same.
    run_script("cacc_study.py", *common, "--variants", "qdeco", "vindependent", "--out", out, "--report-only")
    assert os.path.getmtime(record) == before
    again = json.loads(open(os.path.join(out, "cacc_study.json")).read())
    assert again["summary"]["catchup"]["variants"] == result["summary"]["catchup"]["variants"]
    # A study JSON passed to --include stands in for its runs in another folder: only the missing one is trained.
    other = str(tmp_path / "other")
    elsewhere = [*common, "--out", other, "--include", os.path.join(out, "cacc_study.json")]
    run_script("cacc_study.py", *elsewhere, "--variants", "qdeco", "vindependent", "qdeco_eq5")
    assert sorted(os.listdir(os.path.join(other, "runs"))) == ["catchup_qdeco_eq5_seed0"]
    merged = json.loads(open(os.path.join(other, "cacc_study.json")).read())
    rows = merged["summary"]["catchup"]["variants"]
    assert [row["label"] for row in rows] == ["Q-Deco", "V-Independent", "Q-Deco, Eq. 5 as written"]
    assert rows[:2] == result["summary"]["catchup"]["variants"]
    pairs = [(c["a"], c["b"]) for c in merged["summary"]["catchup"]["comparisons"]]
    assert pairs == [("Q-Deco", "Q-Deco, Eq. 5 as written")]
    # The Eq. 5 variant trained with the critic's own Q(s, a^i) as the advantage's first term.
    from sb3_deco import DecoTeam
    from sb3_deco_envs.cacc import parallel_env

    team = DecoTeam.load(os.path.join(other, "runs", "catchup_qdeco_eq5_seed0", "team"), parallel_env)
    assert {model.q_advantage for model in team.models.values()} == {"critic"}
    # ... but only if it was run with the same settings (checked in this process: a script run costs seconds)
    cacc = load_example("cacc_study")
    job = {**result["settings"], "scenario": "catchup", "variant": "qdeco", "seed": 0}
    wanted = {cacc.run_key(job): cacc.job_settings(job)}
    kept = os.path.join(out, "cacc_study.json")
    assert cacc.included_runs([kept], wanted, cacc.run_key, cacc.check_settings)[("catchup", "qdeco", 0)] is not None
    with pytest.raises(ValueError, match="leave it out of --include"):
        wanted = {cacc.run_key(job): cacc.job_settings({**job, "eval_seed": 7})}
        cacc.included_runs([kept], wanted, cacc.run_key, cacc.check_settings)


@pytest.mark.parametrize("study", ["cacc_study", "traffic_study"])
def test_every_study_variant_names_a_learner_and_the_oracles_learn_from_the_team_reward(study):
    if study == "traffic_study":
        pytest.importorskip("sb3_deco_envs.sumo", reason="needs sumo-rl and SUMO: pip install sb3_deco[sumo]")
    module = load_example(study)
    oracles = load_example("oracle_learners")
    import sb3_deco

    for name, spec in module.VARIANTS.items():
        learner = oracles.learner_class(spec[1])
        family = sb3_deco.QDeco if name.startswith("q") else sb3_deco.VDeco
        if name.endswith("_oracle"):
            assert issubclass(learner, family) and learner.reward_source == "team", name
            assert not learner.uses_reward_estimator and learner.consensus_on == ()
        elif spec[1] in ("QDeco", "VDeco"):  # Deco's other variants learn from its estimate
            assert learner.reward_source != "team" and learner.uses_reward_estimator, name


@pytest.mark.scripts
def test_traffic_study_trains_reports_and_reads_back(tmp_path):
    pytest.importorskip("sb3_deco_envs.sumo", reason="needs sumo-rl and SUMO: pip install sb3_deco[sumo]")
    out = str(tmp_path)
    common = ["--net", "grid4x4", "--num-seconds", "20", "--budget", "16", "--n-steps", "8", "--seeds", "0"]
    common += ["--eval-episodes", "1", "--jobs", "1", "--references", "fixed_time", "--out", out]
    printed = run_script("traffic_study.py", *common, "--variants", "vdeco", "vindependent")
    assert "V-Deco" in printed and "Fixed time" in printed
    assert "A − B in delay" in printed and "V-Deco                     − V-Independent (IPPO)" in printed
    result = json.loads(open(os.path.join(out, "traffic_grid4x4.json")).read())
    names = [row["name"] for row in result["variants"]]
    assert names == ["vdeco", "vindependent", "fixed_time"]
    assert [c["b"] for c in result["comparisons"]] == ["V-Independent (IPPO)"]
    assert result["code"]["sb3_deco"] and len(result["code"]["git"] or "0" * 40) == 40
    assert os.path.getsize(os.path.join(out, "traffic_grid4x4.png")) > 10_000
    record = os.path.join(out, "runs", "grid4x4_vdeco_seed0", "record.json")
    before = os.path.getmtime(record)
    run_script("traffic_study.py", *common, "--variants", "vdeco", "vindependent")
    assert os.path.getmtime(record) == before
    again = json.loads(open(os.path.join(out, "traffic_grid4x4.json")).read())
    assert again["variants"] == result["variants"]
    # A study JSON passed to --include stands in for its runs in another folder: only the missing one is run.
    other = str(tmp_path / "other")
    elsewhere = [*common[:-1], other, "--include", os.path.join(out, "traffic_grid4x4.json")]
    run_script("traffic_study.py", *elsewhere, "--variants", "vdeco", "vindependent", "qindependent")
    assert sorted(os.listdir(os.path.join(other, "runs"))) == ["grid4x4_qindependent_seed0"]
    merged = json.loads(open(os.path.join(other, "traffic_grid4x4.json")).read())
    assert [row["name"] for row in merged["variants"]] == ["qindependent", "vdeco", "vindependent", "fixed_time"]
    assert [row for row in merged["variants"] if row["name"] != "qindependent"] == result["variants"]
    # ... but only if it was run with the same settings
    done = run("traffic_study.py", *elsewhere, "--budget", "24")
    assert done.returncode != 0 and "leave it out of --include" in done.stderr
    # Runs with no Deco-counterpart pair (all read back here) print no empty A − B tables, but say why.
    printed = run_script("traffic_study.py", *elsewhere, "--variants", "vindependent", "qindependent")
    assert sorted(os.listdir(os.path.join(other, "runs"))) == ["grid4x4_qindependent_seed0"]
    assert "A − B in delay" not in printed and "No A − B comparison" in printed
    assert "V-Independent (IPPO" in printed and "Q-Independent" in printed


def load_example(name: str):
    examples = os.path.join(ROOT, "examples")
    if examples not in sys.path:
        sys.path.insert(0, examples)  # the scripts import their siblings, as when they run
    spec = importlib.util.spec_from_file_location(name, os.path.join(examples, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # a dataclass looks its module up there
    spec.loader.exec_module(module)
    return module


def test_reward_fit_scores_tell_a_function_of_the_inputs_from_noise():
    fit = load_example("traffic_reward_fit")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(800, 12))
    linear = x @ rng.normal(size=12)
    noise = rng.normal(size=800)
    tr, te = slice(0, 600), slice(600, None)
    assert fit.ridge_r2(x[tr], linear[tr], x[te], linear[te]) > 0.99
    assert fit.mlp_r2(x[tr], linear[tr], x[te], linear[te], seed=0) > 0.9
    assert fit.ridge_r2(x[tr], noise[tr], x[te], noise[te]) < 0.05
    assert fit.mlp_r2(x[tr], noise[tr], x[te], noise[te], seed=0) < 0.05


@pytest.mark.scripts
def test_reward_fit_script_on_short_episodes(tmp_path):
    pytest.importorskip("sb3_deco_envs.sumo", reason="needs sumo-rl and SUMO: pip install sb3_deco[sumo]")
    args = ["--num-seconds", "300", "--episodes", "2", "--rewards", "queue", "--out", str(tmp_path)]
    printed = run_script("traffic_reward_fit.py", *args)
    assert "queue" in printed
    result = json.loads(open(os.path.join(str(tmp_path), "reward_fit_grid4x4.json")).read())
    assert list(result["results"]) == ["queue"]
    # 60 steps of 5 s per episode; every score is a finite number
    assert all(row["steps"] == 120 for row in result["results"].values())
    assert all(np.isfinite(v) for row in result["results"].values() for v in row.values())
    assert os.path.getsize(os.path.join(str(tmp_path), "reward_fit_grid4x4.png")) > 10_000


@pytest.mark.scripts
def test_thread_study_times_each_setting_in_its_own_process_and_writes_its_table(tmp_path):
    out = str(tmp_path)
    printed = run_script(
        "thread_study.py", "--budget", "1024", "--repeats", "1", "--learners", "Q-Deco, batched env",
        "--conditions", "alone", "--out", out,
    )  # fmt: skip
    assert "torch's own" in printed and "one thread" in printed
    result = json.loads(open(os.path.join(out, "thread_study.json")).read())
    one = result["summary"]["Q-Deco, batched env | one thread | alone"]
    own = result["summary"]["Q-Deco, batched env | torch's own | alone"]
    assert one["threads"] == 1 and own["threads"] >= 1 and one["ratio_to_one_thread"] == 1.0
    # The phases are timed inside the whole learn, so together they cannot exceed it.
    for row in (one, own):
        assert 0 < row["collection"] + row["rollout ends"] + row["update"] <= row["learn"]
    assert abs(own["ratio_to_one_thread"] - own["learn"] / one["learn"]) < 1e-12
    assert os.path.getsize(os.path.join(out, "thread_study.png")) > 10_000


@pytest.mark.scripts
def test_tune_spread_gives_every_learner_the_same_trials_and_resumes(tmp_path):
    out = str(tmp_path)
    tiny = ["--learners", "qdeco", "vindependent", "--timesteps", "512", "--seeds", "1", "--evaluations", "1",
            "--eval-episodes", "1", "--out", out]  # fmt: skip
    printed = run_script("tune_spread.py", "--trials", "1", *tiny)
    assert "qdeco" in printed and "vindependent" in printed
    printed = run_script("tune_spread.py", "--trials", "1", *tiny)  # resumes from the journals
    result = json.loads(open(os.path.join(out, "tune_spread.json")).read())
    assert result["settings"]["timesteps"] == 512 and result["code"]["sb3_deco"]
    for learner in ("qdeco", "vindependent"):
        trials = result["learners"][learner]["trials"]
        assert [t["number"] for t in trials] == [0, 1] and trials[0]["params"] != trials[1]["params"]
        best = yaml.safe_load(open(os.path.join(out, f"{learner}.yml")).read())[learner]
        assert best["env_kwargs"] == {"N": 4, "max_cycles": 30} and best["n_envs"] == 8
    # The same search space for every learner; the estimator's and consensus's options only where they exist.
    deco, ippo = (set(result["learners"][k]["trials"][0]["params"]) for k in ("qdeco", "vindependent"))
    assert ippo < deco and deco - ippo == {"estimator_learning_rate", "estimator_epochs", "consensus_rounds"}
    assert os.path.getsize(os.path.join(out, "tune_spread.png")) > 10_000


@pytest.mark.scripts
def test_energy_study_trains_evaluates_on_the_held_out_period_and_resumes(tmp_path):
    out, teams = str(tmp_path / "study"), str(tmp_path / "teams")
    tiny = ["--budget", "256", "--seeds", "0", "--rewards", "coupled", "--episode-days", "2", "--eval-days", "2"]
    common = [*tiny, "--out", out, "--teams", teams]
    printed = run_script("energy_study.py", *common, "--variants", "qdeco", "ippo")
    assert "Q-Deco" in printed and "IPPO" in printed and "CityLearn RBC" in printed and "Q-Deco vs IPPO" in printed
    result = json.loads(open(os.path.join(out, "energy_study.json")).read())
    runs = {r["variant"]: r for r in result["runs"]}
    # Deco keeps its estimators' R² of every rollout (here one, 2 copies x 128 steps); IPPO has no estimator.
    assert [step for step, _ in runs["qdeco"]["estimator_r2"]] == [256] and runs["ippo"]["estimator_r2"] is None
    # ... and its estimates' own-direction R² on the held-out period, one per building; IPPO none.
    own = runs["qdeco"]["own_direction_r2"]
    assert sorted(own) == [f"building_{i}" for i in range(5)] and all(math.isfinite(v) for v in own.values())
    assert runs["ippo"]["own_direction_r2"] is None
    for kept in runs.values():
        evaluation = kept["evaluation"]
        assert evaluation["steps"] == 47  # the two held-out days
        assert evaluation["team_return_coupled"] == pytest.approx(-evaluation["district_cost"] / 5)
        settings = {"budget": 256, "n_envs": 2, "eval_split": "eval", "episode_days": 2, "eval_days": 2}
        assert kept["settings"] == settings and kept["code"]["sb3_deco"]
    references = result["references"]
    assert references["no control"]["cost_total"] == pytest.approx(1.0)
    assert references["CityLearn RBC"]["controller"] == "citylearn.agents.rbc.BasicBatteryRBC"
    (pair,) = [c for c in result["summary"]["coupled"]["comparisons"] if c["b"] == "ippo"]
    ippo, qdeco = runs["ippo"]["evaluation"]["district_cost"], runs["qdeco"]["evaluation"]["district_cost"]
    assert pair["saving_per_seed"] == [pytest.approx(ippo - qdeco)]
    assert os.path.getsize(os.path.join(out, "energy_study.png")) > 10_000
    # A run whose record exists is read back, not trained again.
    record = os.path.join(out, "records", "coupled_qdeco_seed0.json")
    before = os.path.getmtime(record)
    run_script("energy_study.py", *common, "--variants", "qdeco", "ippo", "--report-only")
    assert os.path.getmtime(record) == before
    assert json.loads(open(os.path.join(out, "energy_study.json")).read())["runs"] == result["runs"]
    # ... unless it was run with other settings (checked in this process: a script run costs seconds)
    energy = load_example("energy_study")
    job = {**settings, "budget": 512, "out": out, "reward": "coupled", "variant": "qdeco", "seed": 0}
    with pytest.raises(ValueError, match="pass another --out"):
        energy.one_run(job)


def test_the_credit_beds_own_direction_r2_is_one_for_the_true_reward_and_not_for_a_flat_one(one_torch_thread):
    import networkx as nx

    from sb3_deco import DecoTeam, EstimatorConfig
    from sb3_deco_envs.credit_bed import CreditBed

    credit = load_example("credit_assignment")
    bed = CreditBed(n_agents=4, coupling="neighbour")

    def true_mean_reward(states: np.ndarray, joint: np.ndarray) -> np.ndarray:
        local = states.reshape(-1, 4, bed.n_states).argmax(axis=2)
        actions = joint.reshape(-1, 4, 4).argmax(axis=2)  # one-hot Discrete(4) blocks
        return np.array([bed.rewards(s, a).mean() for s, a in zip(local, actions, strict=True)])

    class Probe(credit.BedVDeco):
        """Measures, at the rollout's end, the R² of the true r̄ and of a flat estimate in place of its own."""

        def finish_rollout_with(self, r_hat: np.ndarray) -> None:
            super().finish_rollout_with(r_hat)
            own = self._estimate_team_reward
            self.probes = []
            for estimate in (true_mean_reward, lambda states, joint: np.full(len(states), 0.3)):
                self._estimate_team_reward = estimate
                self.probes.append(credit.own_direction_r2(self, self.bed, self.index))
            self._estimate_team_reward = own

    team = DecoTeam(Probe, lambda: CreditBed(n_agents=4, coupling="neighbour"), nx.cycle_graph(4), n_envs=2, seed=0,
                    n_steps=32, batch_size=64, estimator=EstimatorConfig(form="terms"))  # fmt: skip
    for i, model in enumerate(team.models.values()):
        model.bed, model.index = bed, i
    team.learn(64)
    for model in team.models.values():
        assert -1.0 < model.own_r2 < 1.0  # recorded after each rollout, from a barely fitted estimate
        assert model.probes[0] == pytest.approx(1.0, abs=1e-9)
        assert model.probes[1] <= 0.0  # a flat estimate explains none of it


@pytest.mark.parametrize("warmup", [0, 10_000])
def test_the_credit_studys_actor_warmup_zeroes_only_the_actors_advantages(warmup, one_torch_thread):
    import networkx as nx

    from sb3_deco import DecoTeam
    from sb3_deco_envs.credit_bed import CreditBed

    credit = load_example("credit_assignment")
    bed = CreditBed(n_agents=2, horizon=4)
    team = DecoTeam(credit.BedQDeco, lambda: CreditBed(n_agents=2, horizon=4), nx.cycle_graph(2), n_envs=2, seed=0,
                    n_steps=16, batch_size=32)  # fmt: skip
    for i, model in enumerate(team.models.values()):
        model.bed, model.index, model.mode, model.statistics = bed, i, "critic", []
        model.team_models, model.actor_warmup = list(team.models.values()), warmup
    team.learn(64)
    for model in team.models.values():
        assert (not model.rollout_buffer.advantages.any()) == (warmup > 0)
        assert model.rollout_buffer.returns.any()  # the critic's targets are left as they were
    # The critic's own advantage is still computed and measured against the exact one during the warm-up.
    assert np.isfinite(team.models["agent_0"].statistics[-1]["corr_critic"])


def test_the_credit_studys_gamma_and_objective_reach_every_learner(monkeypatch, one_torch_thread):
    credit = load_example("credit_assignment")
    teams = []

    class Recorded(credit.DecoTeam):  # type: ignore[name-defined]
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            teams.append(self)

    monkeypatch.setattr(credit, "DecoTeam", Recorded)
    options = {"critic_architecture": "mlp", "critic_epochs": 0, "estimator_kappa": None, "estimator_form": "terms",
               "estimator": {}}  # fmt: skip
    for chosen in (options, {**options, "gamma": 0.5, "objective": "average"}):
        credit.run({"n_agents": 2, "horizon": 4}, "critic", 0, 128, 2, 1, chosen)
        models = teams[-1].models.values()
        expected = (chosen.get("gamma", 0.99), chosen.get("objective", "discounted"))
        assert {(m.gamma, m.objective) for m in models} == {expected}


@pytest.mark.scripts
def test_credit_study_writes_its_record_table_and_figure(tmp_path):
    args = ["--agents", "2", "--seeds", "0", "--modes", "critic", "vdeco", "--budget", "512", "--n-envs", "2"]
    out = run_script("credit_assignment.py", *args, "--estimator-form", "terms", "--out", str(tmp_path))
    assert "own-direction R²" in out
    with open(tmp_path / "credit_discrete_own_h1_terms.json") as f:
        record = json.load(f)
    assert {r["mode"] for r in record["runs"]} == {"critic", "vdeco"}
    assert all(r["own_r2"] is not None and len(r["own_r2_curve"]) == len(r["curve"]) for r in record["runs"])
    assert (tmp_path / "credit_discrete_own_h1_terms.png").stat().st_size > 0


def test_the_spread_study_reads_a_searched_entry_and_swaps_in_the_terms_estimator(tmp_path):
    train = load_example("train_spread")
    searched = os.path.join(ROOT, "docs", "studies", "data", "tune_spread", "qdeco.yml")
    args = train.Args(algo="qdeco", hyperparams=searched)
    hyper = train.file_hyperparams(args)
    kept = yaml.safe_load(open(searched).read())["qdeco"]
    assert hyper["learning_rate"] == kept["learning_rate"] and "env_kwargs" not in hyper and "n_envs" not in hyper
    terms = train.with_estimator_form(hyper, "terms")
    # The joint estimator's tuned step size, passes and pooled network are not the terms form's: its defaults stand.
    assert terms["estimator"] == {"form": "terms"} and not any(k.startswith("estimator_") for k in terms)
    assert terms["learning_rate"] == hyper["learning_rate"] and terms["consensus_kwargs"] == hyper["consensus_kwargs"]
    assert train.run_tag(train.Args(algo="qdeco", hyperparams=searched, estimator_form="terms")) == "qdeco_file_terms"
    # An entry tuned on another task is refused, naming both.
    with pytest.raises(ValueError, match=r"n_envs=8.*this run has n_envs=4"):
        train.file_hyperparams(train.Args(algo="qdeco", hyperparams=searched, n_envs=4))
    other = tmp_path / "other.yml"
    other.write_text(yaml.safe_dump({"qdeco": {**kept, "env_kwargs": {"N": 6, "max_cycles": 30}}}))
    with pytest.raises(ValueError, match=r"'N': 6"):
        train.file_hyperparams(train.Args(algo="qdeco", hyperparams=str(other)))
    # An oracle reads its Deco's entry; a file without the learner's entry is refused, not read as no settings.
    oracle = train.file_hyperparams(train.Args(algo="qdeco_oracle", hyperparams=searched))
    assert oracle == hyper
    assert train.ALGOS["qdeco_oracle"].reward_source == train.ALGOS["vdeco_oracle"].reward_source == "team"
    with pytest.raises(ValueError, match=r"no vdeco entry nor a default one; its entries: \['qdeco'\]"):
        train.file_hyperparams(train.Args(algo="vdeco_oracle", hyperparams=searched))
