"""The event-level environment: one decision per update, behind the shield.

* Holds equal to a per-check trajectory's inter-event times give that trajectory's states bit for
  bit (with the shield on a certified trajectory, and without it on any): the event loop's holds
  are the per-check env's steps and its shield is the per-check shield.
* The vector env equals ``SyncVectorEnv`` of single envs step for step; seeds reproduce; the
  environment checkers of Gymnasium and Stable-Baselines3 pass.
* A trained event-level trigger acts on per-check observations as it acted in its env.
"""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.vector import SyncVectorEnv

from etc_gym.agents.train_settings import QUIET, TrainSettings
from etc_gym.baselines import make_rule
from etc_gym.envs.etc_env import EventTriggeredEnv
from etc_gym.envs.event_env import EventLevelEnv, EventLevelVectorEnv
from etc_gym.envs.event_grid import fraction_choices, hold_choices
from etc_gym.plants import get_plant

EX1 = get_plant("example1")


def _per_check_run(plant, policy, x0, horizon):
    """The per-check single env under ``policy``: the update steps and the state after every step."""
    env = EventTriggeredEnv(plant, horizon=horizon)
    obs, _ = env.reset(seed=0, options={"initial_state": x0})
    updates, states = [0], []
    state = None
    k = 0
    while True:
        action, state = policy.predict(obs, state=state)
        obs, _, terminated, truncated, info = env.step(int(action))
        if info["updated"] and k > 0:
            updates.append(k)
        states.append(env.state.copy())
        k += 1
        if terminated or truncated:
            return updates, states


@pytest.mark.parametrize(("plant_name", "shielded"), [("example1", True), ("example2", True), ("example1", False)])
def test_holds_of_a_per_check_trajectory_give_its_states_bit_for_bit(plant_name, shielded):
    plant = get_plant(plant_name)
    horizon = 4.0
    x0 = plant.initial_set("reference")[0]
    if shielded:  # the greedy certified rule: it updates exactly where the shield would force it
        policy = make_rule("greedy_certified", plant)
    else:  # any trajectory (no shield): updates every 37 check periods
        policy = make_rule("time_triggered", plant, period=37 * plant.task.dt)
    updates, states = _per_check_run(plant, policy, x0, horizon)
    inter = np.diff(updates + [len(states)])
    holds = np.unique(inter)
    env = EventLevelEnv(plant, holds=holds, horizon=horizon, shield_rho=0.0 if shielded else None)
    env.reset(seed=0, options={"initial_state": x0})
    at = 0
    for i, hold in enumerate(inter.tolist()):
        obs, _, terminated, truncated, info = env.step(int(np.searchsorted(holds, hold)))
        at += hold
        assert info["hold"] == hold and not info["forced"]  # the shield forces where the trajectory updated
        assert env.state.tobytes() == states[at - 1].tobytes(), f"update {i + 1} at step {at}"
        if terminated or truncated:
            break
    assert at == len(states) and truncated


@pytest.mark.parametrize("hold_mode", ["steps", "fraction"])
def test_the_vector_env_equals_sync_vector_env_of_single_envs(hold_mode):
    kwargs = {"horizon": 3.0, "hold_mode": hold_mode}
    vector = EventLevelVectorEnv("example1", num_envs=3, **kwargs)
    sync = SyncVectorEnv([lambda: EventLevelEnv("example1", **kwargs) for _ in range(3)])
    a, b = vector.reset(seed=11)[0], sync.reset(seed=11)[0]
    assert a.tobytes() == b.tobytes()
    rng = np.random.default_rng(2)
    ended = 0
    for k in range(40):
        actions = rng.integers(0, vector.single_action_space.n, 3)
        x, y = vector.step(actions), sync.step(actions)
        for p, q in zip(x[:4], y[:4]):
            assert np.asarray(p).tobytes() == np.asarray(q).tobytes(), k
        ended += int(np.count_nonzero(x[3]))
    assert ended >= 1  # the autoreset (NEXT_STEP) was compared too


def test_seeds_reproduce_and_differ():
    def run(seed):
        env = EventLevelVectorEnv("example1", num_envs=2, horizon=2.0)
        obs = [env.reset(seed=seed)[0]]
        for k in range(5):
            obs.append(env.step(np.array([k % 7, 20]))[0])
        return np.concatenate(obs).tobytes()

    assert run(3) == run(3) and run(3) != run(4)


def test_gymnasium_and_sb3_env_checkers_pass():
    import warnings

    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(EventLevelEnv("example1", horizon=2.0), skip_render_check=True)
        sb3_check_env(EventLevelEnv("example1", horizon=2.0, hold_mode="fraction", lookahead=True))


def test_fraction_holds_are_fractions_of_the_greedy_hold():
    """Fraction 1 holds as the greedy certified rule holds; smaller fractions update earlier."""
    env = EventLevelVectorEnv("example1", num_envs=1, hold_mode="fraction", horizon=25.0)
    env.reset(seed=0, options={"initial_set": "paper", "index": 0})
    greedy_updates, _ = _per_check_run(EX1, make_rule("greedy_certified", EX1), EX1.initial_set("paper")[0], 25.0)
    at = 0
    for i in range(4):
        _, _, _, _, info = env.step(np.array([env.single_action_space.n - 1]))
        at += int(info["hold"][0])
        assert at == greedy_updates[i + 1]
    half = env.fractions.size // 2
    _, _, _, _, info = env.step(np.array([half]))
    assert info["hold"][0] < greedy_updates[5] - greedy_updates[4]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"holds": [0, 3]}, "increasing positive"),
        ({"holds": [5, 3]}, "increasing positive"),
        ({"holds": [10**6]}, "past the episode"),
        ({"hold_mode": "fraction", "fractions": [0.5, 1.5]}, r"in \(0, 1\]"),
        ({"hold_mode": "sometimes"}, "hold_mode must be one of"),
        ({"lookahead": True}, "lookahead needs hold_mode='fraction'"),
        ({"shield_rho": 1.0}, "rho"),
        ({"disturbance": "piecewise_constant", "disturbance_amplitude": 0.05}, "nominal model only"),
    ],
)
def test_bad_settings_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EventLevelVectorEnv("example1", num_envs=2, **kwargs)


def test_bad_hold_counts_and_actions_are_refused():
    with pytest.raises(ValueError, match=r"count \(hold_count\) must be an integer in \[1, 1024\], got 0"):
        hold_choices(100, 0)
    with pytest.raises(ValueError, match=r"count \(hold_count\) must be an integer in \[1, 1024\], got 0"):
        fraction_choices(0)
    env = EventLevelEnv("example1", horizon=1.0)
    env.reset(seed=0)
    for bad in (-1, len(env.holds), 2.5, True):
        with pytest.raises(ValueError, match="an index into holds"):
            env.step(bad)
    vector = EventLevelVectorEnv("example1", num_envs=2, horizon=1.0)
    vector.reset(seed=0)
    with pytest.raises(ValueError, match="integers in"):
        vector.step(np.array([0, 99]))


@pytest.mark.slow
def test_a_trained_event_level_trigger_acts_per_check_as_in_its_env(tmp_path):
    """Train a few thousand decisions; the trigger file loads as a per-check trigger whose updates
    from the validation starts are those of its network in the event-level env."""
    from etc_gym.agents import load_trigger, train_trigger
    from etc_gym.agents.events import EventLevelTrigger
    from etc_gym.agents.hyperparams import get_hyperparams
    from etc_gym.evaluation import evaluate_certified

    hp = get_hyperparams("example1", "event").with_overrides(
        total_timesteps=2048, eval_freq=1024, checkpoint_freq=1024, n_validation_states=2, eval_horizon=4.0
    )
    hp = hp.with_overrides(train_env={**hp.train_env, "horizon": 4.0})
    result = train_trigger(EX1, out_dir=tmp_path / "run", settings=TrainSettings(hyperparams=hp), report=QUIET)
    trigger = load_trigger(result.best_path)
    assert isinstance(trigger, EventLevelTrigger)
    starts = EX1.initial_set("paper")[:3]
    per_check = evaluate_certified(trigger, starts, config=None, reference=False, deviation=False)
    assert per_check.aggregate["breaches_avoidable"] == 0
    env = EventLevelVectorEnv(
        EX1, num_envs=3, hold_mode="fraction", lookahead=True, max_hold=trigger.longest_hold * trigger.dt
    )
    env.reset(seed=0)
    env.core.reset_episodes(env._batch, np.arange(3), starts)
    env._obs = env.core.observe(env._batch)
    env._decide(np.arange(3))
    obs, counts, done = env._seen.copy(), np.zeros(3, dtype=int), np.zeros(3, dtype=bool)
    while not done.all():
        picks = np.argmax(trigger.trigger.action_probabilities(obs), axis=1)
        obs, _, terminated, truncated, _ = env.step(picks)
        counts += ~done
        done |= terminated | truncated
    assert counts.tolist() == [e.updates for e in per_check.episodes]


@pytest.mark.slow
def test_every_plant_has_an_event_level_id_for_make_and_make_vec():
    import gymnasium as gym

    from etc_gym.envs.registration import PLANT_OF_ID, events_id, register_plant, unregister_plant
    from etc_gym.plants import define_plant

    for env_id, plant in PLANT_OF_ID.items():
        env = gym.make(events_id(env_id), horizon=1.0)
        assert isinstance(env.unwrapped, EventLevelEnv) and env.unwrapped.plant.name == plant
        vector = gym.make_vec(events_id(env_id), num_envs=2, vectorization_mode="vector_entry_point", horizon=1.0)
        assert isinstance(vector, EventLevelVectorEnv) and vector.num_envs == 2
    import sympy as sp

    y, z, u = sp.symbols("y z u")
    plant = define_plant("events_textbook", [y, z], [u], [y * z, z + u - y**2], gains=[[0, -2]], domain=0.5)
    env_id = register_plant(plant, horizon=2.0)
    try:
        env = gym.make(events_id(env_id))
        env.reset(seed=0)
        _, _, _, _, info = env.step(0)
        assert info["hold"] == 1 and env.unwrapped.plant.same_model(plant)
    finally:
        unregister_plant(env_id)
    assert events_id(env_id) not in gym.registry


def test_tampered_event_level_metadata_is_refused_with_one_line():
    from stable_baselines3 import PPO

    from etc_gym.agents.events import EventLevelTrigger, event_trigger_from_metadata, make_event_training_env
    from etc_gym.agents.learned import LearnedTrigger

    venv = make_event_training_env(EX1, 2, 0, hold_mode="fraction", horizon=1.0)
    model = PPO("MlpPolicy", venv, n_steps=8, batch_size=8, device="cpu")
    fractions = [float(f) for f in venv.get_attr("fractions")[0]]
    meta = {
        "decisions": "event",
        "hold_mode": "fraction",
        "fractions": fractions,
        "train_dt": 0.003,
        "shield_rho": 0.0,
        "longest_hold_steps": 100,
    }
    assert isinstance(event_trigger_from_metadata(LearnedTrigger(model, EX1, metadata=meta)), EventLevelTrigger)
    bad_values = {
        "fractions": fractions[::-1],
        "hold_mode": "x" * 10_000,
        "lookahead": "yes",
        "longest_hold_steps": 0,
        "train_dt": float("nan"),
    }
    for key, bad in bad_values.items():
        with pytest.raises(ValueError, match=key) as caught:
            event_trigger_from_metadata(LearnedTrigger(model, EX1, metadata={**meta, key: bad}))
        assert "\n" not in str(caught.value) and len(str(caught.value)) < 300
