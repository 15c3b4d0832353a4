"""The update-or-hold environment: registration, checkers, determinism, behaviour, bad input."""

from __future__ import annotations

import re
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from scipy.integrate import solve_ivp
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import etc_gym
from etc_gym.envs.etc_env import EventTriggeredEnv
from etc_gym.envs.registration import ID_FAMILIES
from etc_gym.plants.registry import BUILTIN_PLANTS

IDS = list(etc_gym.ENV_IDS)


@pytest.mark.parametrize("env_id", IDS)
def test_make_and_both_env_checkers(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an unexpected checker warning fails the test
        gym_check_env(env.unwrapped, skip_render_check=True)
        sb3_check_env(env.unwrapped, warn=True)
    env.close()


def test_make_works_in_a_fresh_interpreter_without_import():
    code = (
        "import gymnasium as gym\n"
        f"for i in {IDS!r}:\n"
        "    env = gym.make('etc_gym:' + i)\n"
        "    obs, _ = env.reset(seed=0)\n"
        "    assert env.observation_space.contains(obs)\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")


@pytest.mark.parametrize("env_id", IDS)
def test_identical_seeds_give_identical_trajectories(env_id):
    def rollout(seed):
        env = gym.make(env_id, horizon=0.5)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        observations, rewards = [obs], []
        done = False
        while not done:
            obs, reward, term, trunc, _ = env.step(int(rng.integers(2)))
            observations.append(obs)
            rewards.append(reward)
            done = term or trunc
        return np.array(observations), np.array(rewards)

    obs_a, rew_a = rollout(3)
    obs_b, rew_b = rollout(3)
    obs_c, _ = rollout(4)
    assert np.array_equal(obs_a, obs_b) and np.array_equal(rew_a, rew_b)
    assert not np.array_equal(obs_a[0], obs_c[0])


@pytest.mark.parametrize("name", ["example1", "example2", "mip"])
def test_always_update_is_close_to_continuous_control(name):
    """With an update at every check period the sampled loop tracks u = K(x(t)) to O(dt)."""
    env = EventTriggeredEnv(plant=name, horizon=5.0)
    obs, _ = env.reset(seed=0, options={"initial_set": "paper", "index": 0})
    plant = env.plant
    x0 = env.state
    done = False
    states = [x0]
    while not done:
        _, _, term, trunc, _ = env.step(1)
        states.append(env.state)
        done = term or trunc
    assert not term
    times = env.dt * np.arange(len(states))

    def closed_loop(_t, x):
        return plant.vector_field(x[None], plant.control(x[None]))[0]

    ref = solve_ivp(closed_loop, (0, times[-1]), x0, t_eval=times, rtol=1e-10, atol=1e-12, method="LSODA").y.T
    scale = np.max(np.abs(ref), axis=0) + 1e-12
    rel_err = np.max(np.abs(np.array(states) - ref) / scale)
    assert rel_err < 0.05, rel_err


def test_always_hold_on_example1_ends_in_failure():
    """Holding u = -2 v0 forever drives v to the open-loop equilibrium near 1/2, outside S_1."""
    env = EventTriggeredEnv(plant="example1")
    env.reset(seed=0, options={"initial_set": "paper", "index": 0})
    done, steps = False, 0
    while not done:
        _, reward, term, trunc, info = env.step(0)
        steps += 1
        done = term or trunc
    assert term and not trunc
    assert info["failed"] and info["reward_terms"]["failure"] == -env.config.failure_penalty
    assert steps * env.dt < env.horizon


@pytest.mark.parametrize("plant", ["example1", "mip"])
def test_error_cost_prices_the_distance_moved_since_the_last_update(plant):
    """The error term is -error_cost |x(t_i) - x(t_k + dt)|^2 dt, computed here from the true
    states: x(t_i) is the state of the last update; the single and batched envs agree."""
    cost = 7.0
    env = EventTriggeredEnv(plant=plant, error_cost=cost)
    plain = EventTriggeredEnv(plant=plant)
    x0 = np.asarray(env.plant.initial_set("reference")[0], dtype=float)
    env.reset(seed=0, options={"initial_state": x0})
    plain.reset(seed=0, options={"initial_state": x0})
    vec = gym.make_vec(ID_FAMILIES["paper"].env_id(plant), num_envs=2, error_cost=cost)
    vec.reset(seed=0, options={"initial_state": x0})
    held = previous = x0
    for action in [1, 0, 0, 0, 1, 0, 0]:
        _, reward, _, _, info = env.step(action)
        _, reward_plain, _, _, _ = plain.step(action)
        _, vreward, _, _, vinfo = vec.step(np.array([action, action]))
        if action:
            held = previous
        x = env.state
        expected = -cost * float(np.sum((held - x) ** 2)) * env.dt
        assert info["reward_terms"]["error"] == pytest.approx(expected, rel=1e-9, abs=1e-300)
        assert expected < 0.0  # the state moves within every period: the held input's error is priced
        assert reward == pytest.approx(reward_plain + expected, rel=1e-12, abs=1e-15)
        assert vreward[0] == reward and vinfo["reward_terms"]["error"][0] == info["reward_terms"]["error"]
        previous = x
    with pytest.raises(ValueError, match="error_cost must be a non-negative"):
        EventTriggeredEnv(plant=plant, error_cost=-1.0)


def test_info_reports_every_term_and_the_reward_is_their_sum():
    env = EventTriggeredEnv(plant="example1", update_cost=0.5, state_cost=2.0)
    env.reset(seed=1)
    _, reward, _, _, info = env.step(1)
    assert info["updated"] and "inter_event_time" in info
    assert info["inter_event_time"] == 0.0  # reset at t0 is an event; update again at t0
    terms = info["reward_terms"]
    # the paper's terms (a term added to the step joins them)
    assert {"update", "state", "failure", "error"} <= set(terms)
    from etc_gym.envs.step import REWARD_TERMS

    assert tuple(terms) == REWARD_TERMS  # the step's terms, in their order
    assert terms["error"] == 0.0  # error_cost defaults to 0: the holding error is not priced
    assert reward == pytest.approx(sum(terms.values()))
    assert terms["update"] == -0.5
    assert terms["state"] == pytest.approx(-2.0 * info["state_cost"])
    _, _, _, _, info2 = env.step(0)
    assert not info2["updated"] and "inter_event_time" not in info2
    for _ in range(3):
        env.step(0)
    _, _, _, _, info3 = env.step(1)
    assert info3["inter_event_time"] == pytest.approx(5 * env.dt)
    for key in ("time", "error_norm", "threshold", "lyapunov_before", "lyapunov_after", "stability_violation"):
        assert key in info3


def test_observation_decodes_to_state_and_error():
    env = EventTriggeredEnv(plant="example2")
    obs, _ = env.reset(seed=2)
    for _ in range(7):
        obs, *_ = env.step(0)
    decoded = env.codec.decode(obs)
    assert np.allclose(decoded.state, env.state, rtol=1e-6, atol=1e-9)
    held = env._batch.held_state[0]
    assert np.allclose(decoded.held_state, held, rtol=1e-6, atol=1e-8)
    assert decoded.time_since_update == pytest.approx(7 * env.dt, rel=1e-6)


# ---------------------------------------------------------------------------------------------
# bad input


@pytest.mark.parametrize("action", [2, -1, 0.5, "1", None, np.array([0, 1]), np.int64(3)])
def test_bad_action_is_rejected(action):
    env = EventTriggeredEnv(plant="example1")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="0 \\(hold"):
        env.step(action)


@pytest.mark.parametrize(("flag", "as_int"), [(True, 1), (False, 0), (np.True_, 1), (np.False_, 0)])
def test_boolean_actions_are_1_and_0_as_for_gymnasiums_discrete(flag, as_int):
    """``Discrete(2).contains(True)`` is True: the single and the vector env take booleans as 1 and 0."""
    import gymnasium as gym

    from etc_gym.envs import EventTriggeredVectorEnv

    assert gym.spaces.Discrete(2).contains(flag) or np.ndim(flag) == 0
    by_flag, by_int = EventTriggeredEnv(plant="example1"), EventTriggeredEnv(plant="example1")
    by_flag.reset(seed=0)
    by_int.reset(seed=0)
    for _ in range(3):
        got, want = by_flag.step(flag), by_int.step(as_int)
        assert got[0].tobytes() == want[0].tobytes() and got[4]["updated"] is want[4]["updated"] is bool(as_int)
    flags, ints = EventTriggeredVectorEnv("example1", num_envs=3), EventTriggeredVectorEnv("example1", num_envs=3)
    flags.reset(seed=1)
    ints.reset(seed=1)
    got = flags.step(np.array([flag, not flag, flag], dtype=bool))[0]
    assert got.tobytes() == ints.step(np.array([as_int, 1 - as_int, as_int]))[0].tobytes()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"dt": 0.0}, "dt must be a positive"),
        ({"dt": -1e-3}, "dt must be a positive"),
        ({"horizon": 0}, "horizon must be a positive"),
        ({"horizon": float("nan")}, "horizon must be a positive"),
        ({"substeps": 0}, "substeps must be an integer from 1 to 10000"),
        ({"update_cost": -1.0}, "update_cost must be a non-negative"),
        ({"sigma": -0.1}, "sigma must be a positive"),
        ({"manifold_order": 1}, r"manifold_order must be an integer in \[2, 30\] or None"),
        ({"plant": "cartpole"}, "unknown plant 'cartpole'; known plants: " + re.escape(str(list(BUILTIN_PLANTS))[:-1])),
        ({"not_an_option": 1}, r"unknown environment setting\(s\) \['not_an_option'\]; allowed: \['dt', 'horizon'"),
    ],
)
def test_bad_constructor_arguments(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        EventTriggeredEnv(**kwargs)


@pytest.mark.parametrize(
    "options, match",
    [
        ({"initial_state": [0.1, 0.0, 0.0]}, "must have shape \\(2,\\)"),
        ({"initial_state": [0.9, 0.0]}, "outside the domain"),
        ({"initial_state": [np.nan, 0.0]}, "must be finite"),
        ({"initial_set": "nope"}, "unknown initial_set 'nope'.*allowed: \\['paper', 'reference'\\]"),
        ({"initial_set": "paper", "index": 10}, "index must be an integer in \\[0, 9\\]"),
        ({"seed_me": 1}, "unknown reset option.*allowed"),
    ],
)
def test_bad_reset_options(options, match):
    env = EventTriggeredEnv(plant="example1")
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options=options)


def test_step_before_reset_is_an_error():
    with pytest.raises(RuntimeError, match="reset"):
        EventTriggeredEnv(plant="example1").step(1)


def test_env_pickles_and_continues_identically():
    import pickle

    env = EventTriggeredEnv(plant="example2")
    env.reset(seed=0)
    env.step(0)
    clone = pickle.loads(pickle.dumps(env))
    for action in (1, 0, 0, 1):
        a, b = env.step(action), clone.step(action)
        assert np.array_equal(a[0], b[0]) and a[1] == b[1]


@pytest.mark.faults
def test_step_after_the_episode_ended_is_an_error_until_reset():
    env = EventTriggeredEnv(plant="example1", dt=0.01, horizon=0.05)
    env.reset(seed=0)
    truncated = False
    for _ in range(5):
        _, _, terminated, truncated, _ = env.step(1)
        assert not terminated
    assert truncated
    with pytest.raises(RuntimeError, match=r"episode has ended \(step returned truncated=True\).*reset\(\)"):
        env.step(0)
    env.reset(seed=1)
    env.step(0)  # a new episode steps again


@pytest.mark.faults
def test_step_after_termination_is_an_error():
    env = EventTriggeredEnv(plant="example1")
    env.reset(options={"initial_state": np.array([0.4, 0.16])})  # near the edge of S_1: holding leaves it
    for _ in range(10_000):
        obs, _, terminated, truncated, _ = env.step(0)
        if terminated or truncated:
            break
    assert terminated
    with pytest.raises(RuntimeError, match="terminated=True"):
        env.step(1)
