"""The natively batched env: the same episodes as SyncVectorEnv of single envs, bit for bit."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import etc_gym
from etc_gym.envs.etc_env import EventTriggeredEnv
from etc_gym.envs.registration import ID_FAMILIES
from etc_gym.envs.vector_env import EventTriggeredVectorEnv
from etc_gym.plants import get_plant

IDS = list(etc_gym.ENV_IDS)
EXAMPLE1_ID = ID_FAMILIES["paper"].env_id("example1")
EXAMPLE2_ID = ID_FAMILIES["paper"].env_id("example2")
PLANT = etc_gym.PLANT_OF_ID


def assert_identical(a, b, path="") -> None:
    """Same structure, dtypes, shapes and values (NaN equal to NaN) all the way down."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (path, sorted(a), sorted(b))
        for key in a:
            assert_identical(a[key], b[key], f"{path}/{key}")
        return
    if isinstance(a, tuple):
        assert isinstance(b, tuple) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_identical(x, y, f"{path}[{i}]")
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape, (path, a.dtype, b.dtype, a.shape, b.shape)
    if a.dtype == object:
        for x, y in zip(a, b):
            assert (x is None) == (y is None), path
            if x is not None:
                assert_identical(x, y, path)
        return
    assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), (path, a, b)


def action_sequence(n_envs: int, steps: int, seed: int) -> np.ndarray:
    """Env 0 always holds (Example 1 then fails), env 1 always updates, the others are random."""
    rng = np.random.default_rng(seed)
    probability = rng.uniform(0.05, 0.6, size=n_envs)
    probability[0], probability[1] = 0.0, 1.0
    return (rng.random((steps, n_envs)) < probability).astype(np.int64)


def compare_with_sync(env_id, mode, steps, seed=0, n_envs=5, max_episode_steps=None, **kwargs):
    """Step the native env and SyncVectorEnv of single envs side by side; count episode ends."""
    limit = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    ref = gym.make_vec(
        env_id, num_envs=n_envs, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode}, **limit, **kwargs
    )
    native = EventTriggeredVectorEnv(PLANT[env_id], num_envs=n_envs, autoreset_mode=mode, **limit, **kwargs)
    assert_identical(ref.reset(seed=seed), native.reset(seed=seed), "reset")
    terminated = truncated = 0
    for t, actions in enumerate(action_sequence(n_envs, steps, seed)):
        expected = ref.step(actions)
        got = native.step(actions)
        for name, x, y in zip(("obs", "reward", "terminated", "truncated", "info"), expected, got):
            assert_identical(x, y, f"step {t} {name}")
        terminated += int(expected[2].sum())
        truncated += int(expected[3].sum())
    return terminated, truncated


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
@pytest.mark.parametrize("env_id", IDS)
def test_batched_env_equals_sync_vector_env_of_single_envs_across_autoresets(env_id, mode):
    # A short horizon, so that episodes are truncated and reset several times.
    terminated, truncated = compare_with_sync(env_id, mode, steps=130, horizon=0.1)
    assert truncated >= 5


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_batched_env_equals_sync_with_failures_on_example1(mode):
    # With a 30 ms check period always-hold leaves S_1 after ~50 steps: failed episodes,
    # truncated ones and autoresets of both kinds in one run.
    terminated, truncated = compare_with_sync(
        "etc_gym/CenterManifoldExample1-v0", mode, steps=220, seed=3, dt=0.03, horizon=1.8
    )
    assert terminated >= 2 and truncated >= 4


@pytest.mark.parametrize("env_id", IDS)
def test_batched_env_equals_sync_with_a_step_limit(env_id):
    terminated, truncated = compare_with_sync(
        env_id, AutoresetMode.SAME_STEP, steps=40, seed=1, n_envs=3, max_episode_steps=17, horizon=1.0
    )
    assert truncated >= 6  # every 17 steps for each env


def test_partial_reset_with_autoreset_disabled_matches_sync():
    env_id = EXAMPLE1_ID
    kwargs = {"horizon": 0.03}
    ref = gym.make_vec(
        env_id, num_envs=3, vectorization_mode="sync", vector_kwargs={"autoreset_mode": "Disabled"}, **kwargs
    )
    native = EventTriggeredVectorEnv("example1", num_envs=3, autoreset_mode=AutoresetMode.DISABLED, **kwargs)
    assert_identical(ref.reset(seed=7), native.reset(seed=7))
    actions = np.array([1, 0, 1])
    for _ in range(10):  # the horizon is 10 steps: every episode ends on the 10th
        out_ref, out = ref.step(actions), native.step(actions)
        assert_identical(out_ref, out)
    assert out[3].all()
    with pytest.raises(RuntimeError, match="reset_mask"):
        native.step(actions)
    mask = np.array([True, False, True])
    assert_identical(ref.reset(options={"reset_mask": mask}), native.reset(options={"reset_mask": mask.copy()}))
    mask = np.array([False, True, False])
    assert_identical(ref.reset(options={"reset_mask": mask}), native.reset(options={"reset_mask": mask.copy()}))
    assert_identical(ref.step(actions), native.step(actions))


def test_make_vec_returns_the_native_env_with_its_arguments():
    for mode in ("vector_entry_point", None):
        env = gym.make_vec(EXAMPLE2_ID, num_envs=4, vectorization_mode=mode, horizon=0.5)
        assert isinstance(env.unwrapped, EventTriggeredVectorEnv)
        assert env.num_envs == 4 and env.unwrapped.plant.name == "example2" and env.unwrapped.horizon == 0.5
        assert env.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
        obs, _ = env.reset(seed=0)
        assert obs.shape == (4, 2 * 3 + 4) and obs.dtype == np.float32 and env.observation_space.contains(obs)
        obs, reward, term, trunc, _ = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs) and reward.shape == term.shape == trunc.shape == (4,)
    env = gym.make_vec(EXAMPLE1_ID, num_envs=2, vector_kwargs=None, autoreset_mode=AutoresetMode.SAME_STEP)
    assert env.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP


def test_seeding_follows_sync_vector_env():
    native = EventTriggeredVectorEnv("example1", num_envs=3)
    single = EventTriggeredEnv("example1")
    obs, _ = native.reset(seed=11)
    for i in range(3):
        assert np.array_equal(obs[i], single.reset(seed=11 + i)[0])
    obs, _ = native.reset(seed=[5, None, 2])
    assert np.array_equal(obs[0], single.reset(seed=5)[0]) and np.array_equal(obs[2], single.reset(seed=2)[0])
    assert native.np_random_seed[0] == 5 and native.np_random_seed[2] == 2
    a, _ = native.reset()
    b, _ = native.reset()
    assert not np.array_equal(a, b)  # unseeded resets continue each stream


@pytest.mark.parametrize(
    ("seed", "error", "match"),
    [
        (1.5, TypeError, "non-negative int"),
        (True, TypeError, "non-negative int"),
        ("7", TypeError, "non-negative int"),
        (-1, ValueError, "non-negative int, got -1"),
        ([1.5, 2, 3], TypeError, "each seed in the list.*1.5"),
        ([0, None, -3], ValueError, "got -3"),
        ([1, 2], ValueError, "list of 3 seeds, got 2"),
    ],
)
def test_bad_seeds_are_refused_before_any_stream_changes(seed, error, match):
    native = EventTriggeredVectorEnv("example1", num_envs=3)
    native.reset(seed=4)
    before = [rng.bit_generator.state for rng in native._rngs]
    with pytest.raises(error, match=match):
        native.reset(seed=seed)
    assert [rng.bit_generator.state for rng in native._rngs] == before


def test_reset_options_apply_to_every_sub_env():
    native = EventTriggeredVectorEnv("example1", num_envs=4)
    obs, info = native.reset(seed=0, options={"initial_set": "paper", "index": 3})
    x0 = native.plant.initial_set("paper")[3]
    assert np.array_equal(native.state, np.tile(x0, (4, 1)))
    assert np.allclose(info["lyapunov"], native.plant.lyapunov(x0)) and info["_lyapunov"].all()
    with pytest.raises(ValueError, match="initial_set"):
        native.reset(options={"initial_set": "nope"})


def test_bad_arguments_are_rejected_with_clear_errors():
    with pytest.raises(ValueError, match="num_envs"):
        EventTriggeredVectorEnv("example1", num_envs=0)
    with pytest.raises(ValueError, match="autoreset_mode"):
        EventTriggeredVectorEnv("example1", num_envs=2, autoreset_mode="sometimes")
    with pytest.raises(ValueError, match="max_episode_steps"):
        EventTriggeredVectorEnv("example1", num_envs=2, max_episode_steps=0)
    with pytest.raises(ValueError, match="substeps"):
        EventTriggeredVectorEnv("example1", num_envs=2, substeps=0)
    env = EventTriggeredVectorEnv("example1", num_envs=2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, dtype=int))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3, dtype=int))
    with pytest.raises(ValueError, match="0 \\(hold"):
        env.step(np.array([0, 2]))
    with pytest.raises(ValueError, match="reset_mask"):
        env.reset(options={"reset_mask": np.array([1, 0])})
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=[1, 2, 3])


def test_substeps_and_single_env_agree_with_batched_rows():
    """The batch-of-one fast path (floats) and the array path give the same numbers."""
    native = EventTriggeredVectorEnv("mip", num_envs=3, substeps=3, horizon=0.05)
    singles = [EventTriggeredEnv("mip", substeps=3, horizon=0.05) for _ in range(3)]
    obs, _ = native.reset(seed=2)
    for i, env in enumerate(singles):
        assert np.array_equal(obs[i], env.reset(seed=2 + i)[0])
    for actions in action_sequence(3, 20, 4):
        obs, reward, _, _, info = native.step(actions)
        for i, env in enumerate(singles):
            o, r, term, trunc, inf = env.step(int(actions[i]))
            assert np.array_equal(obs[i], o) and reward[i] == r
            assert info["lyapunov_after"][i] == inf["lyapunov_after"]
            if term or trunc:
                env.reset()


def test_a_plant_object_and_its_name_give_the_same_episodes():
    """The env takes a Plant object (used as is) or a name; manifold_order picks the order of h^a."""
    plant = get_plant("example2")
    by_object = EventTriggeredVectorEnv(plant, num_envs=3, horizon=0.1)
    by_name = EventTriggeredVectorEnv("example2", num_envs=3, horizon=0.1)
    assert by_object.plant is plant and by_name.plant.fingerprint == plant.fingerprint
    assert_identical(by_object.reset(seed=4), by_name.reset(seed=4))
    for t, actions in enumerate(action_sequence(3, 30, 5)):
        assert_identical(by_object.step(actions), by_name.step(actions), f"step {t}")
    # another order of the approximate manifold: the same for an object and a name
    order = 4 if plant.manifold_order != 4 else 6
    other = EventTriggeredVectorEnv(plant, num_envs=2, manifold_order=order)
    assert other.plant.manifold_order == order and other.plant.fingerprint != plant.fingerprint
    single = EventTriggeredEnv("example2", manifold_order=order)
    assert single.plant.fingerprint == other.plant.fingerprint
    obs, _ = other.reset(seed=9)
    assert np.array_equal(obs[0], single.reset(seed=9)[0])
    with pytest.raises(TypeError, match="Plant or a plant name"):
        EventTriggeredVectorEnv(42, num_envs=2)
    with pytest.raises(ValueError, match="unknown environment setting"):
        EventTriggeredVectorEnv(plant, num_envs=2, plant_name="example2")


@pytest.mark.parametrize("scenario", ["nominal", "disturbed", "noisy", "lossy"])
def test_stepping_in_place_equals_stepping_into_new_arrays_across_resets_and_threads(monkeypatch, scenario):
    """The batched env steps its private batch in place (``in_place=True``); the evaluator gets new
    arrays each step.  Both, serial and in blocks on two threads (256 rows: above the threaded
    loop's minimum), give the same numbers, through partial resets of rows, and the arrays read
    before an ordinary step keep their values."""
    from etc_gym.envs.config import EnvConfig
    from etc_gym.envs.core import EventTriggeredCore

    plant = get_plant("example1")
    rows, steps = 256, 40
    rng = np.random.default_rng(7)
    low, high = 0.3 * np.asarray(plant.domain_low), 0.3 * np.asarray(plant.domain_high)
    x0 = rng.uniform(low, high, size=(rows, plant.n))
    restarts = rng.uniform(low, high, size=(steps, 8, plant.n))
    actions = (rng.random((steps, rows)) < 0.3).astype(np.int64)
    runs = {}
    for threads, in_place in (("1", False), ("1", True), ("2", True), ("2", False)):
        monkeypatch.setenv("ETC_GYM_JIT_THREADS", threads)
        core = EventTriggeredCore(plant, EnvConfig(scenario=scenario))
        assert core.jit_threads == int(threads)
        generators = [np.random.default_rng(1000 + i) for i in range(rows)]
        batch = core.initial_batch(x0, generators if not core.nominal else None)
        outputs = []
        for t in range(steps):
            before = batch.state
            kept = before.copy()
            out = core.step(batch, actions[t], in_place=in_place)
            if not in_place:
                assert np.array_equal(before, kept), "an ordinary step changed an array read before it"
            outputs.append((out.observation, out.reward, out.terminated, out.info, batch.state.copy()))
            if t % 5 == 4:  # restart 8 rows in place (as the batched env's autoreset does)
                index = (np.arange(8) * 31 + t) % rows
                fresh = [np.random.default_rng(5000 + 10 * t + i) for i in range(8)]
                core.reset_episodes(batch, index, restarts[t], fresh if not core.nominal else None)
        runs[threads, in_place] = outputs
    reference = runs["1", False]
    for key, outputs in runs.items():
        for t, (expected, got) in enumerate(zip(reference, outputs)):
            for name, x, y in zip(("obs", "reward", "terminated", "info", "state"), expected, got):
                assert_identical(x, y, f"{key} step {t} {name}")
