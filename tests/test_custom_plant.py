"""Bring your own plant: define_plant / register_plant, the env checkers, the evaluator, PPO, and speed.

The plant is the textbook center-manifold example y' = y z, z' = -z + a y^2 (a = -1) with the
input on the stable part: y' = y z, z' = z + u - y^2, u = -2 z.  Its numbers are derived by hand
in the tests (never copied from the library's output).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time

import gymnasium as gym
import numpy as np
import pytest
import sympy as sp
from plant_helpers import textbook_plant

from etc_gym.envs.registration import env_name_for, register_plant, registered_plants, unregister_plant
from etc_gym.plants import (
    PlantError,
    TaskChoices,
    analyze,
    clear_memory_cache,
    define_plant,
    get_plant,
)

PLANT_CODE = """
import sympy as sp
from etc_gym.envs import register_plant
from etc_gym.plants import AnalysisChoices, TaskChoices, define_plant

y, z, u = sp.symbols("y z u")
PLANT = define_plant(
    "{name}",
    states=[y, z],
    inputs=[u],
    vector_field=[y * z, z + u - y**2],
    gains=[[0, -2]],
    domain=0.5,
    analysis=AnalysisChoices(manifold_order=6),
    task=TaskChoices(dt=0.05, horizon=5.0),
)
ENV_ID = register_plant(PLANT, id_prefix={prefix!r})
"""


@pytest.fixture(scope="module")
def env_id(tmp_path_factory):
    patch = pytest.MonkeyPatch()
    patch.setenv("ETC_GYM_CACHE", str(tmp_path_factory.mktemp("cache")))
    plant = textbook_plant()
    env_id = register_plant(plant)
    yield env_id
    unregister_plant(env_id)
    patch.undo()


def test_ids_and_analysis_of_a_user_plant(env_id):
    assert env_id == "etc_gym/TextbookCm-v0"
    assert registered_plants()[env_id] == "textbook_cm"
    plant = get_plant("textbook_cm")
    a = plant.analysis
    # By hand: A = [[0, 0], [0, 1]], B = [0; 1], K = [0, -2]; T = I, E = 0; A_K = -1.
    assert np.allclose(a.A, [[0, 0], [0, 1]]) and np.allclose(a.B, [[0], [1]]) and np.allclose(a.K, [[0, -2]])
    assert np.allclose(a.M, np.eye(2)) and np.allclose(a.A_K, [[-1]])
    # Manifold h = -y^2 - 2 y^4 - 12 y^6 (hand recursion, see test_center_manifold_checks), p = 3, c = -1.
    y = a.y_symbols[0]
    assert sp.expand(a.series.manifold(6)[0] - (-(y**2) - 2 * y**4 - 12 * y**6)) == 0
    assert plant.reduced_exponent == 3 and a.reduced_leading[0] == pytest.approx(-1.0)
    # P from -2 P = -1: P = 1/2.  B2 K1 = [0, -2], |P B2 K1| = 1:
    # sigma_sf bound (1 - 1/2) * 1 / (2 * 1) = 1/4;  trig_4_simple bound 1 / (4 * 1) = 1/4.
    assert np.allclose(a.P, [[0.5]])
    assert plant.sigma_bound_sigma_sf == pytest.approx(0.25, rel=1e-12)
    assert plant.sigma_bound_trig_4_simple == pytest.approx(0.25, rel=1e-12)
    assert plant.reference_sigma == pytest.approx(0.25)  # no sigma given: the admissible bound
    assert plant.initial_set("reference").shape == (10, 2)
    assert plant.task.reference_set == "reference" and "paper" not in plant.task.initial_sets


@pytest.mark.filterwarnings("error")  # an unexpected checker warning fails the test
def test_both_env_checkers_and_make_vec(env_id):
    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id)
    gym_check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(gym.make(env_id))
    vec = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point")
    obs, _ = vec.reset(seed=0)
    assert type(vec).__name__ == "EventTriggeredVectorEnv" and obs.shape == (3, 2 * 2 + 4)
    obs, reward, terminated, truncated, _ = vec.step(np.ones(3, dtype=np.int64))
    assert obs.shape == (3, 8) and reward.shape == (3,)
    # gymnasium.make keywords override the registered defaults
    assert gym.make(env_id, update_cost=0.5).unwrapped.config.update_cost == 0.5


def test_baseline_rule_on_the_user_plant(env_id):
    from etc_gym.baselines import make_rule
    from etc_gym.evaluation import evaluate

    rule = make_rule("sigma_sf", get_plant("textbook_cm"))
    result = evaluate(rule, "reference")
    always = evaluate(make_rule("always", get_plant("textbook_cm")), "reference", reference=False)
    x0 = get_plant("textbook_cm").initial_set("reference")
    for ep, ep_always in zip(result.episodes, always.episodes):
        assert not ep.failed
        assert ep.updates < ep_always.updates / 3  # the rule saves most updates ...
        assert ep.final_norm < np.linalg.norm(x0[ep.index])  # ... and the state still decays


def test_ppo_learns_to_save_updates(env_id):
    """With update_cost 1 and no other cost, never updating is optimal; a few seconds of PPO must
    lower the probability of action 1 (update) from about 1/2."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    torch.set_num_threads(1)
    kwargs = dict(update_cost=1.0, state_cost=0.0, failure_penalty=0.0, horizon=1.0)
    venv = DummyVecEnv([lambda: gym.make(env_id, **kwargs)] * 4)
    venv.seed(0)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=4, learning_rate=3e-3, seed=0, device="cpu")
    obs = venv.reset()

    def update_probability() -> float:
        with torch.no_grad():
            dist = model.policy.get_distribution(model.policy.obs_to_tensor(obs)[0])
            return float(dist.distribution.probs[:, 1].mean())

    before = update_probability()
    start = time.perf_counter()
    model.learn(total_timesteps=768)
    elapsed = time.perf_counter() - start
    after = update_probability()
    print(f"P(update) before {before:.3f}, after {after:.3f}, {elapsed:.1f} s")
    assert 0.3 < before < 0.7
    assert after < before - 0.2, (before, after)
    assert elapsed < 60


def test_cached_analysis_round_trip(env_id):
    """The analysis read back from the disk cache equals a fresh one, term for term and bit for bit
    (how fast it loads is benchmarks/startup.py's business, not a timed test's)."""
    spec = get_plant("textbook_cm").spec
    fresh = analyze(spec, 6, use_cache=False)
    clear_memory_cache()
    from_disk = analyze(spec, 6)  # the disk cache written by the fixture's first analysis
    for d in fresh.series.parts:
        assert fresh.series.parts[d] == from_disk.series.parts[d]
    for d in fresh.series.reduced_parts:
        assert fresh.series.reduced_parts[d] == from_disk.series.reduced_parts[d]
    for key in ("A", "B", "K", "T", "E", "M", "M_inv", "A_K", "P", "K1"):
        assert np.array_equal(getattr(fresh, key), getattr(from_disk, key)), key
    gym.make(env_id).reset(seed=0)


def test_registration_errors(env_id):
    plant = get_plant("textbook_cm")
    assert register_plant(plant) == env_id  # same plant again: no-op
    with pytest.raises(PlantError, match="built-in plant"):
        register_plant(textbook_plant("mip"))
    y, z, u = sp.symbols("y z u")
    other = define_plant(
        "textbook_cm", states=[y, z], inputs=[u], vector_field=[y * z, z + u - 2 * y**2], gains=[[0, -2]], domain=0.5
    )
    with pytest.raises(PlantError, match="different plant is already registered"):
        register_plant(other)
    with pytest.raises(ValueError, match="update_cost"):
        register_plant(plant, env_name="Other", update_cost=-1.0)
    assert env_name_for("my_plant_2") == "MyPlant2"


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"gains": None}, "exactly one of controller"),
        ({"controller": [sp.Symbol("z")]}, "exactly one of controller"),
        ({"gains": [[0, -2, 1]]}, r"gains must be an \(inputs x states\) = \(1, 2\) matrix"),
        ({"domain": -1.0}, "domain must be a positive finite number, got -1.0"),
        ({"domain": [[0.1, 0.1], [1.0, 1.0]]}, "must contain the origin"),
        ({"vector_field": [sp.Symbol("y")]}, "vector_field must have exactly 2 entries"),
        ({"task": TaskChoices(initial_states=[[0.9, 0.0]])}, "outside the domain box"),
    ],
)
def test_define_plant_errors(kwargs, message):
    with pytest.raises(PlantError, match=message):
        textbook_plant("bad_plant", **kwargs)


@pytest.mark.slow
def test_import_path_registration_in_a_fresh_process(tmp_path):
    """``gym.make("module:Id-v0")`` imports the user's module, which registers on import; with the
    disk cache warm, the analysis in that fresh process is read, not recomputed."""
    (tmp_path / "user_plants.py").write_text(PLANT_CODE.format(name="fresh_textbook", prefix=None))
    script = textwrap.dedent(
        """
        import json, time
        t0 = time.perf_counter()
        import gymnasium as gym
        import etc_gym.plants.analysis as analysis
        calls = []
        original = analysis._analyze_uncached
        analysis._analyze_uncached = lambda *a, **k: calls.append(1) or original(*a, **k)
        t1 = time.perf_counter()
        env = gym.make("user_plants:FreshTextbook-v0")
        env.reset(seed=0)
        t2 = time.perf_counter()
        print(json.dumps({"imports": t1 - t0, "make": t2 - t1, "computed": len(calls)}))
        """
    )
    env = {**os.environ, "ETC_GYM_CACHE": str(tmp_path / "cache"), "PYTHONPATH": str(tmp_path)}
    runs = []
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, cwd=tmp_path)
        assert out.returncode == 0, out.stderr
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    assert runs[0]["computed"] == 1  # cold: analysed once
    assert runs[1]["computed"] == 0  # warm: read from the disk cache


@pytest.mark.slow
def test_tutorial_in_the_docs_runs(tmp_path):
    """docs/custom_plants.md's twenty-line example runs as printed (with a smaller PPO budget) and
    prints the hand-derived h^a = -y^2 - 2 y^4, p = 3 and sigma bound 1/4 it claims."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "custom_plants.md").read_text()
    block = text.split("<!-- tutorial", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    assert "total_timesteps=100_000" in block and "num_envs=16" in block
    code = "import torch\ntorch.set_num_threads(1)\n" + block.replace("total_timesteps=100_000", "total_timesteps=256")
    code = code.replace("num_envs=16", "num_envs=4")
    env = {**os.environ, "ETC_GYM_CACHE": str(tmp_path / "cache")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines()[0] == "Matrix([[-2*y**4 - y**2]]) 3 0.25"


def _vector_rollout(plant, seed: int = 3, steps: int = 40) -> np.ndarray:
    """Observations of a user plant's batched env under a fixed action pattern (module level: picklable)."""
    from etc_gym.envs.vector_env import EventTriggeredVectorEnv

    env = EventTriggeredVectorEnv(plant, num_envs=4, horizon=1.0)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for k in range(steps):
        obs, *_ = env.step(np.array([k % 2, 1, 0, k % 3 == 0], dtype=np.int64))
        out.append(obs)
    return np.array(out)


def test_unregistered_plant_object_works_everywhere():
    """A plant made by define_plant and never registered: rules, the evaluator, the envs."""
    from etc_gym.baselines import make_rule
    from etc_gym.envs.etc_env import EventTriggeredEnv
    from etc_gym.evaluation import evaluate

    plant = textbook_plant("never_registered")
    assert "never_registered" not in get_plant.__globals__["REGISTRY"].names()
    result = evaluate(make_rule("sigma_sf", plant), "reference")
    assert result.plant == "never_registered" and result.aggregate["episodes"] == 10
    assert result.aggregate["failures"] == 0
    # The paper's rule updates far less often than every check period (5 s at 50 ms: 100 checks).
    assert result.aggregate["updates_mean"] < 50
    env = EventTriggeredEnv(plant)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)


@pytest.mark.slow
def test_user_plant_vector_env_in_a_spawned_worker():
    """The plant pickles by value: a spawned process (no registration there) steps the same env."""
    import multiprocessing

    plant = textbook_plant("spawned_textbook")
    here = _vector_rollout(plant)
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        there = pool.apply(_vector_rollout, (plant,))
    np.testing.assert_array_equal(here, there)


@pytest.mark.slow
def test_user_plant_vector_env_in_a_ray_worker():
    ray = pytest.importorskip("ray")
    plant = textbook_plant("ray_textbook")
    here = _vector_rollout(plant)
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    # Ray's workers cannot import this test module: ship its functions by value.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

    try:
        there = ray.get(ray.remote(_vector_rollout).remote(plant))
    finally:
        ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
        ray.shutdown()
    np.testing.assert_array_equal(here, there)
