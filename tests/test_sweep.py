"""Sweeps: grid expansion, per-trial records, failure isolation, resuming, local and Ray backends.

One tiny sweep (Example 1: the paper's rule at two thresholds, PPO at one update cost with two
seeds on a budget of 128 steps, a 1 s evaluation horizon on the paper's ten states, plus a trial
made to fail) runs once in local worker processes and once through Ray Tune on a Ray instance
started here with two CPUs; both must give the same merged table.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time

import pytest

from etc_gym.experiments import sweep
from etc_gym.experiments.sweep import Trial, expand_grid, merge_records, run_trial, run_trials
from etc_gym.experiments.sweep.trials import ROBUSTNESS_METRICS
from etc_gym.plants import get_plant

PAPER_SIGMA_EXAMPLE1 = 1.0 / 16.0  # the paper's Example 1 threshold (section "Simulations")
HORIZON = 1.0
EVAL_STATES = 0  # the paper's set only
EXAMPLE1 = get_plant("example1")
EXAMPLE2 = get_plant("example2")
TINY_PPO = {
    "n_envs": 2,
    "n_steps": 64,
    "batch_size": 64,
    "n_epochs": 1,
    "eval_horizon": HORIZON,
    "n_validation_states": 1,
}


def _tiny_grid() -> list[Trial]:
    return expand_grid(
        [EXAMPLE1],
        rules=["sigma_sf"],
        sigma_factors=[0.5, 2.0],
        seeds=[0, 1],
        update_costs=[0.01],
        timesteps=128,
        hyperparams=TINY_PPO,
        horizon=HORIZON,
        eval_states=EVAL_STATES,
    )


def _analytic_trial() -> Trial:
    return Trial(
        "analytic",
        "example1",
        model=EXAMPLE1.fingerprint,
        rule="sigma_sf",
        sigma=PAPER_SIGMA_EXAMPLE1,
        horizon=HORIZON,
        eval_states=EVAL_STATES,
    )


def _failing_trial() -> Trial:
    # A negative threshold passes the grid object but the rule rejects it when the trial runs.
    return dataclasses.replace(_analytic_trial(), sigma=-1.0)


TRIALS = [*_tiny_grid(), _failing_trial()]


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """The tiny grid and a failing trial, run in two worker processes (the tests using it are marked slow)."""
    out = tmp_path_factory.mktemp("sweep_local")
    return out, run_trials(TRIALS, [EXAMPLE1], out, backend="local", workers=2, progress=False)


@pytest.fixture(scope="module")
def ray_session():
    ray = pytest.importorskip("ray", reason='Ray is not installed (pip install "etc-gym[ray]")')
    pytest.importorskip("ray.tune", reason='Ray Tune is not installed (pip install "etc-gym[ray]")')
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _same(a, b) -> bool:
    """Equal rows, NaN equal to NaN."""
    if a.keys() != b.keys():
        return False
    for key in a:
        x, y = a[key], b[key]
        if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
            continue
        if x != y:
            return False
    return True


# -- the grid ------------------------------------------------------------------------------------
def test_grid_is_plants_x_rules_x_sigmas_plus_plants_x_costs_x_seeds():
    from etc_gym.agents import get_hyperparams

    trials = expand_grid(
        [EXAMPLE1, EXAMPLE2],
        seeds=[0, 1, 2],
        update_cost_factors=[1.0, 10.0],
        rules=["sigma_sf"],
        sigma_factors=[0.5, 1.0],
        sigmas=[0.02],
        timesteps=100,
    )
    analytic = [t for t in trials if t.kind == "analytic"]
    ppo = [t for t in trials if t.kind == "ppo"]
    assert len(analytic) == 2 * 3  # plants x (two factors + one absolute sigma)
    assert len(ppo) == 2 * 2 * 3  # plants x costs x seeds
    # sigma factors multiply the paper's sigma of each plant (1/16 for Example 1, 0.03 for Example 2)
    assert sorted(t.sigma for t in analytic if t.plant == "example1") == pytest.approx(
        [0.02, PAPER_SIGMA_EXAMPLE1 / 2, PAPER_SIGMA_EXAMPLE1]
    )
    assert sorted(t.sigma for t in analytic if t.plant == "example2") == pytest.approx([0.015, 0.02, 0.03])
    assert all(t.seed is None and t.update_cost is None for t in analytic)
    # cost factors multiply the update cost of each plant's hyperparameter file
    expected = {
        (p, f * get_hyperparams(p).update_cost, s)
        for p in ("example1", "example2")
        for f in (1.0, 10.0)
        for s in (0, 1, 2)
    }
    got = {(t.plant, t.update_cost, t.seed) for t in ppo}
    assert len(got) == len(expected) and all(
        any(p == q and c == pytest.approx(d) and s == r for (q, d, r) in expected) for (p, c, s) in got
    )
    assert all(t.timesteps == 100 for t in ppo)
    assert len({t.trial_id for t in trials}) == len(trials)
    # every trial carries the fingerprint of its plant's model
    plants = {"example1": EXAMPLE1, "example2": EXAMPLE2}
    assert all(t.model == plants[t.plant].fingerprint and t.model for t in trials)


def test_trial_ids_are_stable_and_cover_every_setting():
    a = Trial("ppo", "example1", seed=0, update_cost=0.01, timesteps=100)
    assert a.trial_id == Trial.from_dict(json.loads(json.dumps(a.to_dict()))).trial_id
    changed = [
        Trial("ppo", "example1", seed=0, update_cost=0.01, timesteps=200),
        Trial("ppo", "example1", seed=1, update_cost=0.01, timesteps=100),
        Trial("ppo", "example1", seed=0, update_cost=0.01, timesteps=100, horizon=2.0),
        Trial("ppo", "example1", seed=0, update_cost=0.01, timesteps=100, eval_states=3),
        Trial("ppo", "example1", seed=0, update_cost=0.01, timesteps=100, hyperparams={"n_envs": 2}),
        Trial("ppo", "example1", model="another model", seed=0, update_cost=0.01, timesteps=100),
        Trial("ppo", "example1", seed=0, update_cost=0.01, timesteps=100, shield_rho=0.0),
    ]
    assert a.trial_id not in {t.trial_id for t in changed}
    assert "rho" not in a.to_dict() and "shield_rho" not in a.to_dict()  # older sweeps keep their ids
    shielded = changed[-1]
    assert "-shield0-seed0-" in shielded.trial_id and shielded.policy == "ppo+shield"
    assert Trial.from_dict(json.loads(json.dumps(shielded.to_dict()))) == shielded
    greedy = Trial("analytic", "example1", rule="greedy_certified", rho=0.3)
    assert "greedy_certified-rho0.3-" in greedy.trial_id and greedy.to_dict()["rho"] == 0.3


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"kind": "analytic", "rule": "greedy_certified"}, "needs a rho and no sigma"),
        ({"kind": "analytic", "rule": "greedy_certified", "rho": 0.1, "sigma": 0.1}, "needs a rho and no sigma"),
        ({"kind": "analytic", "rule": "sigma_sf", "sigma": 0.1, "rho": 0.1}, "only the rules"),
        (
            {"kind": "analytic", "rule": "greedy_certified", "rho": 1.0},
            r"rho must be a finite number in \[0, 1\) or None",
        ),
        ({"kind": "ppo", "seed": 0, "update_cost": 0.1, "timesteps": 5, "shield_rho": -0.1}, "shield_rho must be"),
        ({"kind": "analytic", "rule": "sigma_sf", "sigma": 0.1, "shield_rho": 0.0}, "only PPO trials"),
    ],
)
def test_certificate_fields_of_a_trial_are_checked(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Trial(plant="example1", **kwargs)


def test_grid_adds_greedy_certified_trials_and_shielded_ppo_points():
    trials = expand_grid(
        [EXAMPLE1], seeds=[0, 1], update_costs=[0.01], certified_rhos=[0.0, 0.5], shield_rhos=[None, 0.0], timesteps=64
    )
    greedy = [t for t in trials if t.kind == "analytic"]
    assert [(t.rule, t.rho, t.sigma) for t in greedy] == [
        ("greedy_certified", 0.0, None),
        ("greedy_certified", 0.5, None),
    ]
    ppo = [(t.seed, t.shield_rho) for t in trials if t.kind == "ppo"]
    assert sorted(ppo, key=str) == sorted([(0, None), (1, None), (0, 0.0), (1, 0.0)], key=str)
    with pytest.raises(ValueError, match="certified_rhos"):
        expand_grid([EXAMPLE1], certified_rhos=[1.5])
    with pytest.raises(ValueError, match="give certified_rhos"):
        expand_grid([EXAMPLE1], rules=["greedy_certified"], sigma_factors=[1.0])


def test_a_trial_under_a_named_scenario_is_evaluated_under_it(tmp_path):
    """The sweep takes the same scenario object as the evaluator: the metrics are the evaluator's
    under the plant's named scenario, a new id, and an unknown or impossible name is refused."""
    from etc_gym.agents import comparison_initial_states
    from etc_gym.baselines import make_rule
    from etc_gym.envs.config import EnvConfig
    from etc_gym.evaluation import evaluate

    nominal = _analytic_trial()
    lossy = dataclasses.replace(nominal, eval_scenario="lossy")
    assert (
        lossy.trial_id.startswith("example1-sigma_sf-sigma0.0625-under-lossy-")
        and "eval_scenario" not in nominal.to_dict()
    )
    record = run_trial(lossy, EXAMPLE1)
    direct = evaluate(
        make_rule("sigma_sf", EXAMPLE1, sigma=nominal.sigma),
        comparison_initial_states(EXAMPLE1, EVAL_STATES),
        config=EnvConfig(horizon=HORIZON, scenario="lossy"),
        certificate_rho=0.0,
    )
    assert record["metrics"]["updates_mean"] == direct.aggregate["updates_mean"]
    assert (
        record["metrics"]["updates_mean"] > run_trial(nominal, EXAMPLE1)["metrics"]["updates_mean"]
    )  # lost updates are repeated
    with pytest.raises(ValueError, match="unknown eval_scenario"):
        dataclasses.replace(nominal, eval_scenario="windy")
    with pytest.raises(ValueError, match="no mismatched scenario"):
        expand_grid([EXAMPLE1], rules=["sigma_sf"], sigma_factors=[1.0], eval_scenario="mismatched")


def test_certified_trials_report_d_and_no_avoidable_breach():
    """The greedy certified rule and PPO trained behind the shield keep the certificate; D is measured."""
    greedy = run_trial(
        Trial(
            "analytic",
            "example1",
            model=EXAMPLE1.fingerprint,
            rule="greedy_certified",
            rho=0.0,
            horizon=HORIZON,
            eval_states=EVAL_STATES,
        ),
        EXAMPLE1,
    )
    never_breaks = run_trial(_analytic_trial(), EXAMPLE1)  # the paper's rule: V decreases at every check too
    shielded = run_trial(
        Trial(
            "ppo",
            "example1",
            model=EXAMPLE1.fingerprint,
            seed=0,
            update_cost=0.01,
            timesteps=128,
            hyperparams=TINY_PPO,
            horizon=HORIZON,
            eval_states=EVAL_STATES,
            shield_rho=0.0,
        ),
        EXAMPLE1,
    )
    for record in (greedy, never_breaks, shielded):
        assert record["status"] == "ok", record["error"]
        assert record["metrics"]["breaches_avoidable"] == 0
        assert record["metrics"]["deviation_mean"] > 0  # every one of them holds the control sometimes
    assert greedy["metrics"]["updates_mean"] < never_breaks["metrics"]["updates_mean"]
    assert shielded["details"]["timesteps_trained"] >= 128


@pytest.mark.slow
def test_the_schedule_and_the_planners_are_sweep_trials_below_the_greedy_rule():
    """Every certified trial kind from the same held-out starts: no avoidable breach (strictly
    counted), the open-loop schedule needs no more updates than the planner, which needs fewer
    than greedy; the feedback triggers keep 0 breaches in the robustness columns (perturbed
    starts, a finer integrator), and only certified trials have those columns."""
    rules = ["greedy_certified", "certified_planner", "robust_planner", "exact_schedule"]
    trials = expand_grid([EXAMPLE1], certified_rhos=[0.0], certified_rules=rules, horizon=6.0, eval_states=2)
    assert [t.policy for t in trials] == rules
    records = {t.policy: run_trial(t, EXAMPLE1) for t in trials}
    for name, record in records.items():
        assert record["status"] == "ok", (name, record["error"])
        assert record["metrics"]["breaches_avoidable"] == 0
        assert record["metrics"]["certificate_margin_min"] >= 0.0
    updates = {name: r["metrics"]["updates_mean"] for name, r in records.items()}
    assert updates["exact_schedule"] <= updates["certified_planner"] < updates["greedy_certified"]
    assert updates["robust_planner"] < updates["greedy_certified"]
    assert records["exact_schedule"]["details"]["verified"] == 1.0
    for name in ("greedy_certified", "certified_planner", "robust_planner"):
        metrics = records[name]["metrics"]
        assert metrics["perturbed_breaches_avoidable"] == 0 and metrics["finer_breaches_avoidable"] == 0, name
        assert metrics["perturbed_failures"] == 0 and metrics["finer_failures"] == 0, name
        assert metrics["perturbed_updates_mean"] > 0
    plain = expand_grid([EXAMPLE1], rules=["sigma_sf"], sigmas=[0.1], horizon=2.0, eval_states=2)[0]
    uncertified = run_trial(plain, EXAMPLE1)
    assert all(
        uncertified["metrics"][name] is None or math.isnan(uncertified["metrics"][name]) for name in ROBUSTNESS_METRICS
    )
    event = expand_grid([EXAMPLE1], update_costs=[1.0], shield_rhos=[0.0], decisions="event", timesteps=64)
    assert event[0].policy == "event_ppo+shield" and event[0].hyperparams["decisions"] == "event"
    assert "-event-ppo-cost1-shield0-seed0-" in event[0].trial_id
    with pytest.raises(ValueError, match="behind the shield"):
        expand_grid([EXAMPLE1], update_costs=[1.0], decisions="event")


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"plants": [], "rules": ["sigma_sf"], "sigma_factors": [1.0]}, "at least one plant"),
        ({"plants": [EXAMPLE1], "rules": ["sigma_sf"], "sigma_factors": [0.0]}, "sigma_factors"),
        ({"plants": [EXAMPLE1], "rules": ["sigma_sf"]}, "sigma"),
        ({"plants": [EXAMPLE1]}, "empty"),
        ({"plants": [EXAMPLE1], "update_costs": [-1.0]}, "update_costs"),
        ({"plants": [EXAMPLE1], "update_costs": [0.1], "hyperparams": {"n_env": 2}}, "unknown hyperparameter"),
        ({"plants": [EXAMPLE1], "update_costs": [0.1], "seeds": [1, 1]}, "distinct"),
    ],
)
def test_bad_grids_are_refused_with_a_clear_message(kwargs, message):
    with pytest.raises(ValueError, match=message):
        expand_grid(**kwargs)


def test_grid_takes_plant_objects_not_names():
    # Names are resolved at the edge (the command line, get_plant); the grid takes Plant objects.
    with pytest.raises(TypeError, match="Plant"):
        expand_grid(["example1"], rules=["sigma_sf"], sigma_factors=[1.0])


def test_a_trial_refuses_a_plant_of_another_name_or_model():
    ok = Trial("analytic", "example1", model=EXAMPLE1.fingerprint, rule="sigma_sf", sigma=0.05, horizon=0.1)
    for trial, plant in [
        (ok, EXAMPLE2),  # another plant
        (Trial(**(ok.to_dict() | {"model": "another model"})), EXAMPLE1),  # same name, another model
    ]:
        record = run_trial(trial, plant)
        assert record["status"] == "failed" and "is for plant 'example1'" in record["error"]
    assert run_trial(ok, EXAMPLE1)["status"] == "ok"


def test_run_trials_needs_the_plant_object_of_every_trial(tmp_path):
    with pytest.raises(ValueError, match="no plant object"):
        run_trials(_tiny_grid(), [EXAMPLE2], tmp_path, progress=False)


# -- running, failures, resuming ----------------------------------------------------------------------
@pytest.mark.slow
def test_local_sweep_records_every_trial_and_reports_the_failure(local_sweep):
    out, result = local_sweep
    assert result.ran == [t.trial_id for t in TRIALS] and result.skipped == []
    status = {r["trial_id"]: r["status"] for r in result.records}
    assert status == {t.trial_id: ("failed" if t == _failing_trial() else "ok") for t in TRIALS}
    (failed,) = result.failed
    assert "sigma" in failed["error"] and "-1" in failed["error"] and failed["traceback"]
    for trial in TRIALS:  # one atomic file per trial, no temporary file left behind
        on_disk = json.loads(sweep.record_path(out, trial).read_text())
        assert on_disk["trial"] == trial.to_dict() and on_disk["status"] == status[trial.trial_id]
    assert not [p for p in (out / "trials").iterdir() if p.name.endswith(".tmp")]


@pytest.mark.slow
def test_trial_metrics_are_the_evaluator_s_on_the_held_out_test_states(local_sweep):
    """What a worker process reports equals the evaluator run here: the analytic rule at the trial's
    sigma, and the PPO trial's saved best trigger, on the PPO pipeline's held-out test states."""
    from etc_gym.agents import comparison_initial_states, load_trigger
    from etc_gym.baselines import make_rule
    from etc_gym.envs.config import EnvConfig
    from etc_gym.evaluation import evaluate

    out, result = local_sweep
    plant = EXAMPLE1
    states = comparison_initial_states(plant, EVAL_STATES)
    assert len(states) == 10  # the paper's ten initial conditions of Example 1
    kinds = set()
    for record in result.records:
        trial = Trial.from_dict(record["trial"])
        if record["status"] != "ok":
            continue
        if trial.kind == "analytic":
            policy = make_rule("sigma_sf", plant, sigma=trial.sigma)
        else:
            policy = load_trigger(out / "trials" / trial.trial_id / "run" / "best_trigger.zip", plant=plant)
            assert record["details"]["timesteps_trained"] >= trial.timesteps
        kinds.add(trial.kind)
        direct = evaluate(policy, states, config=EnvConfig(horizon=HORIZON), certificate_rho=0.0)
        for name in sweep.METRICS:
            if name in ROBUSTNESS_METRICS:  # uncertified trials: no robustness column
                assert record["metrics"][name] is None, name
                continue
            expected = direct.aggregate[name]
            got = record["metrics"][name]
            assert (got is None and math.isnan(expected)) or got == pytest.approx(expected, rel=1e-12), name
    assert kinds == {"analytic", "ppo"}


@pytest.mark.slow
def test_second_run_skips_finished_trials_and_retries_the_failed_one(local_sweep):
    out, first = local_sweep
    ok_ids = [r["trial_id"] for r in first.records if r["status"] == "ok"]
    stamps = {i: (out / "trials" / f"{i}.json").stat().st_mtime_ns for i in ok_ids}
    again = run_trials(TRIALS, [EXAMPLE1], out, backend="local", workers=1, progress=False)
    assert again.skipped == ok_ids
    assert again.ran == [_failing_trial().trial_id]
    assert {i: (out / "trials" / f"{i}.json").stat().st_mtime_ns for i in ok_ids} == stamps
    assert [r for r in again.records if r["status"] == "ok"] == [r for r in first.records if r["status"] == "ok"]


@pytest.mark.slow
def test_ray_tune_backend_gives_the_same_merged_table(local_sweep, ray_session, tmp_path):
    _, local = local_sweep
    result = run_trials(TRIALS, [EXAMPLE1], tmp_path, backend="ray", progress=False)
    assert [r["trial_id"] for r in result.failed] == [_failing_trial().trial_id], [r["error"] for r in result.failed]
    local_rows, ray_rows = merge_records(local.records), merge_records(result.records)
    assert len(local_rows) == len(ray_rows) == len(TRIALS) - 1  # the two PPO seeds share a row
    (ppo_row,) = [r for r in ray_rows if r["kind"] == "ppo"]
    assert (ppo_row["ok"], ppo_row["seeds"]) == (2, "0 1")
    for a, b in zip(local_rows, ray_rows):
        assert _same(a, b), (a, b)
    # the driver wrote every record where the local backend would have
    assert {p.stem for p in (tmp_path / "trials").glob("*.json")} == {t.trial_id for t in TRIALS}


@pytest.mark.slow
def test_a_record_reduced_to_its_status_is_ignored_with_a_warning_and_its_trial_runs_again(tmp_path):
    trial = _analytic_trial()
    first = run_trials([trial], [EXAMPLE1], tmp_path, backend="local", workers=1, progress=False)
    path = tmp_path / "trials" / f"{trial.trial_id}.json"
    path.write_text(json.dumps({"status": "ok"}))
    with pytest.warns(sweep.RecordWarning, match=f"ignoring trial record .*{trial.trial_id}"):
        again = run_trials([trial], [EXAMPLE1], tmp_path, backend="local", workers=1, progress=False)
    assert again.ran == [trial.trial_id] and again.skipped == []
    assert again.records[0]["metrics"] == first.records[0]["metrics"]
    assert merge_records(again.records) == merge_records(first.records)


def test_record_problem_names_what_is_wrong_with_a_record():
    trial = _analytic_trial()
    good = run_trial(trial, EXAMPLE1)
    assert sweep.record_problem(good, expected_id=trial.trial_id) is None
    other = Trial("analytic", "example1", model=EXAMPLE1.fingerprint, rule="sigma_sf", sigma=0.5)
    cases = {
        "a record is a JSON object, got list": [1, 2, 3],
        "record version": good | {"version": "1"},
        "status must be 'ok' or 'failed'": good | {"status": "done"},
        "no 'trial' object": {k: v for k, v in good.items() if k != "trial"},
        "does not parse": good | {"trial": {"kind": "analytic"}},
        "does not match its trial": good | {"trial": other.to_dict()},
        "missing or not numbers": good | {"metrics": dict.fromkeys(good["metrics"], "12")},
    }
    for message, record in cases.items():
        problem = sweep.record_problem(record, expected_id=trial.trial_id)
        assert problem is not None and message in problem, (message, problem)
    assert "does not match" in sweep.record_problem(good, expected_id="renamed-file")


# -- merged table --------------------------------------------------------------------------------
def _record(seed: int, updates: float, cost_ratio: float, status: str = "ok") -> dict:
    trial = Trial("ppo", "example1", seed=seed, update_cost=0.05, timesteps=10)
    metrics = dict.fromkeys(sweep.METRICS, 1.0) | {"updates_mean": updates, "cost_ratio_mean": cost_ratio}
    return {
        "trial_id": trial.trial_id,
        "trial": trial.to_dict(),
        "status": status,
        "metrics": metrics if status == "ok" else {},
        "error": None if status == "ok" else "boom",
    }


def test_merged_rows_give_mean_and_sample_std_over_seeds():
    rows = merge_records(
        [_record(0, 10.0, 1.0), _record(1, 14.0, 1.2), _record(2, 12.0, 1.1), _record(3, 0.0, 0.0, status="failed")]
    )
    (row,) = rows
    assert (row["trials"], row["ok"], row["failed"], row["seeds"]) == (4, 3, 1, "0 1 2")
    assert row["updates_mean_mean"] == pytest.approx(12.0)
    assert row["updates_mean_std"] == pytest.approx(2.0)  # sqrt(((-2)^2 + 2^2 + 0) / (3 - 1))
    assert row["cost_ratio_mean_std"] == pytest.approx(0.1)
    assert "12 ± 2" in sweep.format_table(rows)
    single = merge_records([_record(0, 10.0, 1.0)])[0]
    assert math.isnan(single["updates_mean_std"])


@pytest.mark.slow
def test_table_and_plots_are_written(local_sweep, tmp_path):
    import csv

    _, result = local_sweep
    rows = merge_records(result.records)
    csv_path, json_path = sweep.write_table(rows, tmp_path)
    with open(csv_path) as handle:
        assert len(list(csv.DictReader(handle))) == len(rows)
    assert len(json.loads(json_path.read_text())) == len(rows)
    (png,) = sweep.plot_pareto(rows, tmp_path)
    assert png.name == "pareto_example1.png" and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# -- command line -------------------------------------------------------------------------------------
def _tiny_argv(out) -> list[str]:
    argv = ["--plants", "example1", "--rules", "sigma_sf", "--sigma-factors", "0.5", "2", "--seeds", "0", "1"]
    argv += ["--update-cost-factors", "--update-costs", "0.01", "--timesteps", "128", "--horizon", str(HORIZON)]
    argv += ["--eval-states", str(EVAL_STATES), "--out", str(out), "--no-progress"]
    return argv + [f"--ppo-set={name}={json.dumps(value)}" for name, value in TINY_PPO.items()]


def test_cli_dry_run_lists_the_grid_of_the_api(tmp_path, capsys):
    assert sweep.main([*_tiny_argv(tmp_path), "--dry-run"]) == 0
    listed = [line.split()[0] for line in capsys.readouterr().out.splitlines()[1:] if line.strip()]
    assert listed == [t.trial_id for t in _tiny_grid()]
    assert not (tmp_path / "trials").exists()


@pytest.mark.slow
def test_cli_resumes_the_sweep_and_writes_table_and_plots(local_sweep, capsys):
    out, _ = local_sweep
    code = sweep.main(_tiny_argv(out))
    printed = capsys.readouterr().out
    assert code == 0
    assert "0 trials run, 4 skipped" in printed
    assert (out / "merged.csv").exists() and (out / "pareto_example1.png").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--plants", "nope"], "unknown plant"),
        (["--rules", "always", "--update-cost-factors"], "cannot be swept over sigma"),
        (["--ppo-set", "n_envs"], "NAME=VALUE"),
        (["--address", "auto"], "--backend ray"),
        (["--rules", "greedy_certified"], "give certified_rhos"),
        (["--certified-rhos", "1.2"], "certified_rhos[0] must be a finite number in [0, 1), got 1.2"),
    ],
)
def test_cli_bad_input_exits_2_with_a_message(argv, message, capsys, tmp_path):
    assert sweep.main([*argv, "--out", str(tmp_path)]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "trials").exists()


def test_unknown_trial_fields_are_refused():
    with pytest.raises(ValueError, match="unknown trial fields"):
        Trial.from_dict(Trial("ppo", "example1", seed=0, update_cost=0.1, timesteps=5).to_dict() | {"lr": 1})


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_the_ray_watcher_ends_a_marked_orphan_of_a_killed_sweep(tmp_path):
    """A process that left the sweep's tree before the watcher could note it (a Ray worker whose
    raylet died with the sweep) carries the sweep's marker in its environment, and is ended."""
    script = f"""
import os, subprocess, sys
from etc_gym.experiments.sweep.reaper import start_reaper
start_reaper()
orphan = "import os, sys, time\\nif os.fork(): os._exit(0)\\nopen(sys.argv[1], 'w').write(str(os.getpid()))\\ntime.sleep(60)"
subprocess.run([sys.executable, "-c", orphan, {str(tmp_path / "orphan")!r}], check=True)
while not os.path.exists({str(tmp_path / "orphan")!r}):
    pass
os.kill(os.getpid(), 9)
"""
    assert subprocess.run([sys.executable, "-c", script], timeout=120).returncode == -signal.SIGKILL
    orphan = int((tmp_path / "orphan").read_text())
    try:
        deadline = time.monotonic() + 30
        while _alive(orphan) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(orphan), "the sweep's orphan outlived the watcher"
    finally:
        with contextlib.suppress(OSError):
            os.kill(orphan, signal.SIGKILL)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_the_ray_watcher_finds_exactly_the_processes_with_the_sweep_s_marker():
    from etc_gym.experiments.sweep import reaper

    sleeper = [sys.executable, "-c", "import time; time.sleep(60)"]
    plain = {k: v for k, v in os.environ.items() if k != reaper.MARKER}
    with_marker = subprocess.Popen(sleeper, env={**plain, reaper.MARKER: "token-1"})
    other_token = subprocess.Popen(sleeper, env={**plain, reaper.MARKER: "token-12"})
    without = subprocess.Popen(sleeper, env=plain)
    try:
        found = reaper.marked("token-1")
        assert with_marker.pid in found
        assert other_token.pid not in found and without.pid not in found
    finally:
        for process in (with_marker, other_token, without):
            process.kill()
            process.wait()


def _alive(pid: int) -> bool:
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False
