"""Learned triggers: a short training run that learns something, save/load, resume, held-out states.

Budgets are tiny (seconds): the point is the pipeline's behaviour, not the benchmark's numbers.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback

from etc_gym import baselines
from etc_gym.agents import (
    LearnedTrigger,
    ResumeError,
    TriggerFileError,
    comparison_initial_states,
    get_hyperparams,
    load_trigger,
    train_trigger,
    validation_initial_states,
)
from etc_gym.agents.hyperparams import HYPERPARAMS
from etc_gym.agents.train_settings import QUIET, TrainReporting, TrainSettings
from etc_gym.envs.config import EnvConfig
from etc_gym.evaluation import evaluate
from etc_gym.plants import get_plant

torch.set_num_threads(1)

EVAL_HORIZON = 2.0  # seconds: the validation runs of these tests only
EXAMPLE1 = get_plant("example1")
EXAMPLE2 = get_plant("example2")


def tiny(plant: str = "example1", **overrides):
    """The plant's hyperparameters with a budget of a few seconds."""
    settings = dict(
        total_timesteps=2048,
        n_envs=4,
        n_steps=128,
        batch_size=256,
        eval_freq=1024,
        checkpoint_freq=512,
        eval_horizon=EVAL_HORIZON,
        n_validation_states=2,
    )
    settings.update(overrides)
    return get_hyperparams(plant).with_overrides(**settings)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A short Example 1 run (shared by the tests that only read its outputs; they are marked slow)."""
    out = tmp_path_factory.mktemp("run")
    hp = tiny(total_timesteps=8192, n_envs=8, n_steps=128, batch_size=512, eval_freq=4096)
    return train_trigger(EXAMPLE1, out_dir=out, seed=0, settings=TrainSettings(hyperparams=hp), report=QUIET)


@pytest.mark.slow
def test_short_training_updates_less_than_always_without_failures(trained):
    """A few seconds of PPO already update less than always-update, at the same cost, never losing the state."""
    trigger = trained.trigger(best=True)
    states = comparison_initial_states(EXAMPLE1, 4)
    config = EnvConfig(horizon=3.0)
    learned = evaluate(trigger, states, config=config, reference=False)
    always = evaluate(baselines.make_rule("always", EXAMPLE1), states, config=config, reference=False)
    assert learned.aggregate["failures"] == 0
    assert learned.aggregate["updates"] < always.aggregate["updates"]
    cost_ratio = [e.cost / a.cost for e, a in zip(learned.episodes, always.episodes)]
    assert max(cost_ratio) < 1.1
    # The learned trigger is a real trigger: it does update (the controller is needed).
    assert learned.aggregate["updates"] > len(states)


@pytest.mark.slow
def test_run_folder_contents_and_learning_curve(trained):
    for name in ("checkpoint.zip", "best_trigger.zip", "trigger.zip", "learning_curve.csv", "config.json"):
        assert (trained.run_dir / name).is_file(), name
    steps = [p["timesteps"] for p in trained.curve]
    assert steps == sorted(steps) and steps[-1] == trained.timesteps == 8192
    assert sum(bool(p.get("best")) for p in trained.curve) >= 1
    lines = (trained.run_dir / "learning_curve.csv").read_text().strip().splitlines()
    assert len(lines) == 1 + len(trained.curve)


@pytest.mark.slow
def test_save_load_gives_identical_actions(trained, tmp_path):
    """Loading a trigger restores the network and the normalization: same actions and probabilities."""
    trigger = trained.trigger(best=False)
    assert trigger.obs_mean is not None  # the run normalized observations
    path = trigger.save(tmp_path / "copy.zip")
    loaded = load_trigger(path, plant=EXAMPLE1)
    assert loaded.plant is EXAMPLE1 and loaded.plant_name == "example1"
    rng = np.random.default_rng(1)
    plant = EXAMPLE1
    x = np.stack([plant.initial_state(rng) for _ in range(256)])
    x_held = x + rng.normal(scale=0.02, size=x.shape)
    from etc_gym.envs.observation import ObservationCodec

    obs = ObservationCodec(plant, 25.0, 0.003).encode(x, x_held, rng.uniform(0, 1.0, size=256))
    a1, _ = trigger.predict(obs)
    a2, _ = loaded.predict(obs)
    np.testing.assert_array_equal(a1, a2)
    assert set(np.unique(a1)) <= {0, 1}
    with torch.no_grad():
        p1 = trigger.model.policy.get_distribution(torch.as_tensor(trigger.normalize(obs))).distribution.probs
        p2 = loaded.model.policy.get_distribution(torch.as_tensor(loaded.normalize(obs))).distribution.probs
    np.testing.assert_array_equal(p1.numpy(), p2.numpy())
    # One observation gives one action, like the analytic rules.
    single, _ = loaded.predict(obs[0])
    assert single.shape == () and single == a1[0]
    # Whole episodes (the hazard trigger carries a state from step to step): same update instants.
    runs = [evaluate(t, "paper", config=EnvConfig(horizon=1.0), reference=False) for t in (trigger, loaded)]
    for r1, r2 in zip(*(r.records for r in runs)):
        np.testing.assert_array_equal(r1.event_times, r2.event_times)


@pytest.mark.slow
def test_normalization_is_applied_inside_the_trigger(trained):
    """predict() takes raw observations: it equals the model acting on VecNormalize's output."""
    trigger = trained.trigger(best=False)
    obs = np.array(
        [[0.1, 0.01, 0.001, -0.002, 0.2, -2.7, -2.0, -1.0], [0.05, 0.0025, 0.0, 0.0, 0.0, -12.0, -2.6, -1.3]],
        dtype=np.float32,
    )
    expected = np.clip(
        (obs - trigger.obs_mean) / np.sqrt(trigger.obs_var + trigger.epsilon), -trigger.clip, trigger.clip
    )
    actions, _ = trigger.model.predict(expected.astype(np.float32), deterministic=True)
    np.testing.assert_array_equal(trigger.predict(obs)[0], actions)


class ConstantPolicy:
    """Stands in for PPO's policy: the same update probability ``p`` at every observation."""

    def __init__(self, p: float) -> None:
        self.p = p

    def get_distribution(self, obs):
        probs = torch.tensor([[1.0 - self.p, self.p]]).repeat(obs.shape[0], 1)
        return type("Dist", (), {"distribution": torch.distributions.Categorical(probs=probs)})()


class ConstantModel:
    def __init__(self, p: float) -> None:
        from gymnasium import spaces

        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(8,))
        self.policy = ConstantPolicy(p)


def test_hazard_decision_fires_at_the_median_hold_time_whatever_the_check_period():
    """A constant hazard: the stochastic policy's hold time is geometric, with median
    ln 2 / -ln(1 - p) training periods; the deterministic trigger fires after that much time,
    at the training period and at a finer check period alike."""
    train_dt = 0.015
    median_periods = 10
    p = 1.0 - 2.0 ** (-1.0 / median_periods)  # P(no update in 10 periods) = 1/2
    trigger = LearnedTrigger(ConstantModel(p), EXAMPLE1, metadata={"train_dt": train_dt})
    for check_dt in (train_dt, 0.003):
        hold = evaluate(trigger, "paper", config=EnvConfig(horizon=3.0, dt=check_dt), reference=False)
        for record in hold.records:
            np.testing.assert_allclose(np.diff(record.event_times), median_periods * train_dt, atol=1e-9)
    # The arg-max of the same policy never updates (p < 1/2): that is why "hazard" is the default.
    argmax = LearnedTrigger(ConstantModel(p), EXAMPLE1, metadata={"train_dt": train_dt}, decision="argmax")
    assert evaluate(argmax, "paper", config=EnvConfig(horizon=1.0), reference=False).aggregate["updates"] == 10


class InterruptAt(BaseCallback):
    """Raise KeyboardInterrupt (as Ctrl-C would) once ``steps`` environment steps are done."""

    def __init__(self, steps: int) -> None:
        super().__init__()
        self.steps = steps

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.steps:
            raise KeyboardInterrupt
        return True


@pytest.mark.slow
def test_resume_continues_step_count_and_learning_curve(tmp_path):
    hp = tiny(total_timesteps=3072, eval_freq=1024, checkpoint_freq=512)
    first = train_trigger(
        EXAMPLE1,
        out_dir=tmp_path,
        seed=3,
        settings=TrainSettings(hyperparams=hp),
        report=TrainReporting(progress_bar=False, callback=InterruptAt(2100)),
    )
    assert first.interrupted
    # Interrupted in the rollout that started at 2048 steps: the run continues from there.
    assert first.timesteps == 2048
    before = [p["timesteps"] for p in first.curve]
    assert before == [1024, 2048]

    # Interrupted again at once: nothing is lost or invented, the run is still at 2048 steps.
    again = train_trigger(
        EXAMPLE1, out_dir=tmp_path, resume=True, report=TrainReporting(progress_bar=False, callback=InterruptAt(0))
    )
    assert again.interrupted and again.timesteps == 2048 and again.curve == first.curve

    second = train_trigger(EXAMPLE1, out_dir=tmp_path, resume=True, report=QUIET)
    assert not second.interrupted
    assert second.timesteps == 3072
    after = [p["timesteps"] for p in second.curve]
    # The curve continues: the points from before the interruption, then new ones at later steps.
    assert after[: len(before)] == before
    assert after[len(before) :] == [3072]
    assert second.curve[: len(before)] == first.curve
    assert second.train_seconds >= first.train_seconds
    # The resumed model is the checkpointed one trained further, not a fresh one.
    assert second.hyperparams.total_timesteps == 3072 and second.hyperparams.n_envs == 4

    # A longer budget on a second resume trains only the difference.
    third = train_trigger(
        EXAMPLE1, out_dir=tmp_path, settings=TrainSettings(total_timesteps=4096), resume=True, report=QUIET
    )
    assert third.timesteps == 4096
    assert [p["timesteps"] for p in third.curve] == [1024, 2048, 3072, 4096]
    # Resuming keeps the run's settings: asking for others is an error, not a silent mix.
    with pytest.raises(ResumeError, match="update_cost"):
        train_trigger(EXAMPLE1, out_dir=tmp_path, settings=TrainSettings(update_cost=0.5), resume=True, report=QUIET)
    with pytest.raises(ResumeError, match="plant 'example1', not 'example2'"):
        train_trigger(EXAMPLE2, out_dir=tmp_path, resume=True, report=QUIET)


def test_resume_errors(tmp_path):
    with pytest.raises(ResumeError, match="no checkpoint"):
        train_trigger(EXAMPLE1, out_dir=tmp_path / "empty", resume=True, report=QUIET)


@pytest.mark.slow
def test_load_trigger_refuses_missing_corrupt_and_foreign_files(trained, tmp_path):
    with pytest.raises(TriggerFileError, match="no such file"):
        load_trigger(tmp_path / "missing.zip")
    garbage = tmp_path / "garbage.zip"
    garbage.write_bytes(b"this is not a zip archive")
    with pytest.raises(TriggerFileError, match="corrupt"):
        load_trigger(garbage)
    truncated = tmp_path / "truncated.zip"
    truncated.write_bytes(trained.best_path.read_bytes()[:5000])
    with pytest.raises(TriggerFileError):
        load_trigger(truncated)
    with pytest.raises(TriggerFileError, match="trained for plant 'example1'"):
        load_trigger(trained.best_path, plant=EXAMPLE2)
    with pytest.raises(ValueError, match=r"shape \(8,\) or \(B, 8\)"):
        load_trigger(trained.best_path).predict(np.zeros((3, 10), dtype=np.float32))


def test_held_out_states_are_disjoint_from_each_other_and_from_training_streams():
    """Validation and test states come from their own streams, not from any training seed's."""
    plant = EXAMPLE1
    val = validation_initial_states(plant, 8)
    test = comparison_initial_states(plant, 10)
    paper = np.asarray(plant.initial_set("paper"))
    np.testing.assert_array_equal(test[: len(paper)], paper)
    assert not np.isin(val, test).any()
    # The training envs draw with seeds seed + i (Gymnasium seeding); none of the first draws
    # of the usual seeds coincides with a held-out state.
    for seed in list(range(64)) + [2026]:
        rng = np.random.default_rng(seed)
        draw = plant.initial_state(rng)
        assert not np.any(np.all(np.isclose(val, draw), axis=1))
        assert not np.any(np.all(np.isclose(test, draw), axis=1))
    # Fixed: the same states every call.
    np.testing.assert_array_equal(val, validation_initial_states(plant, 8))


@pytest.mark.parametrize("plant", sorted(HYPERPARAMS))
def test_hyperparameter_files_are_consistent(plant):
    hp = HYPERPARAMS[plant]
    assert hp.plant == plant
    assert hp.batch_size <= hp.n_steps * hp.n_envs and (hp.n_steps * hp.n_envs) % hp.batch_size == 0
    # Training settings are valid environment settings, and the evaluation is at the plant's defaults.
    EnvConfig(update_cost=hp.update_cost, **hp.train_env).resolved(get_plant(plant))
    assert hp.eval_horizon is None


@pytest.mark.slow
def test_learned_trigger_is_a_policy_like_the_rules(trained):
    """The evaluator treats the learned trigger exactly like an analytic rule."""
    trigger = trained.trigger()
    assert isinstance(trigger, LearnedTrigger)
    result = evaluate(trigger, "paper", config=EnvConfig(horizon=0.5), reference=False)
    assert result.policy["rule"] == "ppo" and result.aggregate["episodes"] == 10
