"""The step of one check period, written once, against an independent numpy oracle, on every path.

* The compiled batched step (:meth:`EventTriggeredCore.step`) equals the oracle of
  ``tests/oracle.py`` bit for bit, on every registered plant and a user plant whose vector field
  calls ``arctanh``, nominal and under every scenario, with episodes that fail.
* The single env (a batch of one, :meth:`EventTriggeredCore.step_single`) equals the batched step,
  the threaded step the serial one, and the same functions interpreted by CPython
  (``NUMBA_DISABLE_JIT=1``) the compiled ones.
* Every path reports every reward term (:data:`etc_gym.envs.step.REWARD_TERMS`), summing to the reward.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from oracle import OracleStep

from etc_gym.envs.config import EnvConfig
from etc_gym.envs.core import EventTriggeredCore
from etc_gym.envs.draws import ScenarioDraws, ScenarioStreams
from etc_gym.envs.etc_env import EventTriggeredEnv
from etc_gym.envs.event_env import EventLevelEnv
from etc_gym.envs.step import REWARD_TERMS
from etc_gym.envs.vector_env import EventTriggeredVectorEnv
from etc_gym.plants import AnalysisChoices, TaskChoices, define_plant, get_plant
from etc_gym.plants.registry import BUILTIN_PLANTS

ROOT = Path(__file__).resolve().parents[1]


def _arctanh_plant():
    """A user plant whose vector field calls arctanh and sin (libm's functions in the step)."""
    y, z, u = sp.symbols("y z u")
    return define_plant(
        "step_test_arctanh",
        states=[y, z],
        inputs=[u],
        vector_field=[y * z, z + u - y**2 + sp.Rational(1, 100) * sp.atanh(z) + sp.atanh(sp.sin(y * z) / 2) / 1000],
        gains=[[0, -2]],
        domain=0.5,
        analysis=AnalysisChoices(manifold_order=4),
        task=TaskChoices(dt=0.05, horizon=5.0),
    )


PLANTS = [*sorted(BUILTIN_PLANTS), "user_arctanh"]
FAILING_STARTS = ("example1", "example2", "mip", "user_arctanh")
"""Plants whose stretched starts (:func:`_starts`) are known to leave the domain when held: the step's
failure rule is compared on them (any other built-in plant is compared on the starts it has)."""


def _plant(name):
    return _arctanh_plant() if name == "user_arctanh" else get_plant(name)


def _starts(plant, count, seed, stretch=1.0):
    """Draws of the plant's distribution, the last ones stretched toward the domain's edge (to fail)."""
    rng = np.random.default_rng(seed)
    x0 = np.array([plant.initial_state(rng) for _ in range(count)])
    for i in range(count - 2, count):
        for factor in (stretch, 1.0):
            if plant.in_domain((x0[i] * factor)[None, :])[0]:
                x0[i] = x0[i] * factor
                break
    return x0


SCENARIOS = {
    "nominal": {},
    "substeps": {"substeps": 3, "error_cost": 2.0, "update_cost": 0.5},
    "disturbed": {"scenario": "disturbed"},
    "band_limited": {"disturbance": "band_limited", "disturbance_amplitude": 0.05, "disturbance_rate": 2.0},
    "noisy": {"scenario": "noisy"},
    "delayed": {"scenario": "delayed", "substeps": 2},
    "lossy": {"scenario": "lossy"},
    "mismatched": {"scenario": "mismatched"},
}


def _scenarios(plant):
    return [name for name in SCENARIOS if name != "mismatched" or plant.spec.parameters]


def _take(draws: ScenarioDraws):
    """The oracle's reader of its own copy of the episodes' draws."""

    def take(kind, rows, count):
        buffer = getattr(draws, kind)
        buffer.ensure(count)
        rows = np.asarray(rows)
        out = np.array([buffer.values[r, buffer.position[r] : buffer.position[r] + count] for r in rows])
        buffer.position[rows] += count
        return out

    return take


def _same(a, b):
    return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)


@pytest.mark.parametrize("name", PLANTS)
def test_compiled_step_equals_the_numpy_oracle_bit_for_bit(name):
    plant = _plant(name)
    for scenario in _scenarios(plant):
        kwargs = SCENARIOS[scenario]
        config = EnvConfig.from_kwargs(dict(kwargs))
        core = EventTriggeredCore(plant, config)
        oracle = OracleStep(plant, config)
        x0 = _starts(plant, 6, 1, stretch=1.6)
        seeds = np.random.SeedSequence(7).spawn(len(x0))
        rngs = [np.random.default_rng(s) for s in seeds]
        batch = core.initial_batch(x0, None if core.nominal else rngs)
        take = None
        if not core.nominal:
            twin = [ScenarioStreams.from_generator(np.random.default_rng(s)) for s in seeds]
            draws = ScenarioDraws(twin, plant.n, plant.m, core.scenario.disturbance == "band_limited")
            take = _take(draws)
        reference = oracle.start(x0, take)
        assert core.observe(batch).tobytes() == reference_observation(oracle, reference).tobytes(), scenario
        steps = 600 if scenario == "nominal" else 150
        actions = np.random.default_rng(3).random((steps, len(x0))) < 0.3
        actions[:, -2:] = False  # the stretched starts hold their first input: they leave the domain
        failures = 0
        for k, update in enumerate(actions):
            out = core.step(batch, update.astype(np.int64))
            expected = oracle.step(reference, update, take)
            where = f"{name} {scenario} step {k}"
            assert out.observation.tobytes() == expected["observation"].tobytes(), where
            assert _same(out.reward, expected["reward"]), where
            for key, value in expected.items():
                if key in ("observation", "reward") or (key == "lost" and core.nominal):
                    continue
                got = out.info[key]
                if isinstance(value, dict):
                    assert list(got) == list(REWARD_TERMS), where
                    assert all(_same(got[t], value[t]) for t in value), (where, key)
                else:
                    assert _same(got, value), (where, key, got, value)
            assert _same(batch.state, reference.state) and _same(batch.held_input, reference.held_input), where
            failures += int(np.count_nonzero(out.terminated))
        if scenario == "nominal" and name in FAILING_STARTS:
            assert failures > 0, f"{name}: no episode failed; the failure rule is not exercised"


def reference_observation(oracle, b):
    from oracle import observation

    return observation(oracle.plant, b.measured, b.held_state, b.time - b.last_event_time)


@pytest.mark.parametrize("name", PLANTS)
def test_single_env_equals_the_batched_step(name):
    """A batch of one (the single env's reused buffers) gives the batched rows' values, the info
    compared by repr (every bit, -0.0 included)."""
    plant = _plant(name)
    for scenario in ("nominal", "noisy", "lossy"):
        kwargs = SCENARIOS[scenario]
        single = EventTriggeredEnv(plant, **kwargs)
        x0 = _starts(plant, 1, 5)[0]
        obs, _ = single.reset(seed=0, options={"initial_state": x0})
        core = EventTriggeredCore(plant, EnvConfig.from_kwargs(dict(kwargs)))
        rngs = [np.random.default_rng(0), np.random.default_rng(1)]  # row 0: the single env's stream
        batch = core.initial_batch(np.stack([x0, x0]), rngs)
        assert obs.tobytes() == core.observe(batch)[0].tobytes()
        for k, action in enumerate(np.random.default_rng(2).integers(0, 2, 300).tolist()):
            obs, reward, terminated, truncated, info = single.step(action)
            out = core.step(batch, np.array([action, action]))
            assert obs.tobytes() == out.observation[0].tobytes(), k
            assert repr(reward) == repr(float(out.reward[0]))
            expected = _row_info(out.info, 0)
            assert repr(info) == repr(expected), k
            if terminated or truncated:
                break


def _row_info(info, i):
    out = {}
    for key, value in info.items():
        if key == "inter_event_time":
            if info["updated"][i] and np.isfinite(value[i]):
                out[key] = float(value[i])
        elif isinstance(value, dict):
            out[key] = {k: float(v[i]) for k, v in value.items()}
        elif isinstance(value, np.ndarray) and value.ndim > 1:
            out[key] = value[i].copy()
        else:
            item = value[i].item()
            out[key] = item if type(item) is bool else float(item)
    return out


def test_every_path_reports_every_reward_term_summing_to_the_reward():
    plant = get_plant("example1")
    env = EventTriggeredEnv(plant, error_cost=1.0)
    env.reset(seed=0)
    _, reward, *_, info = env.step(1)
    assert tuple(info["reward_terms"]) == REWARD_TERMS
    assert sum(info["reward_terms"].values()) == pytest.approx(reward, abs=1e-15)
    vec = EventTriggeredVectorEnv(plant, num_envs=3, error_cost=1.0)
    vec.reset(seed=0)
    _, rewards, *_, vinfo = vec.step(np.array([1, 0, 1]))
    assert tuple(k for k in vinfo["reward_terms"] if not k.startswith("_")) == REWARD_TERMS
    np.testing.assert_allclose(sum(vinfo["reward_terms"][k] for k in REWARD_TERMS), rewards, atol=1e-15)
    events = EventLevelEnv(plant, error_cost=1.0)
    events.reset(seed=0)
    _, reward, *_, einfo = events.step(3)
    assert tuple(einfo["reward_terms"]) == REWARD_TERMS
    assert sum(einfo["reward_terms"].values()) == pytest.approx(reward, rel=1e-12)


@pytest.mark.parametrize("name", ["example1", "mip"])
def test_the_threaded_step_gives_the_serial_bits(name, monkeypatch):
    plant = get_plant(name)
    x0 = _starts(plant, 160, 4)  # 160 rows: two blocks of at least 64 (the threaded path)
    results = []
    for threads in ("1", "2"):
        monkeypatch.setenv("ETC_GYM_JIT_THREADS", threads)
        core = EventTriggeredCore(plant)
        batch = core.initial_batch(x0)
        steps = []
        for update in np.random.default_rng(0).random((50, len(x0))) < 0.2:
            out = core.step(batch, update.astype(np.int64))
            steps.append(out.observation.tobytes() + out.reward.tobytes() + batch.state.tobytes())
        results.append(steps)
        assert min(core._jit_threads, len(x0) // 64) == int(threads)  # the path under test was taken
    assert results[0] == results[1]


_INTERPRETED = """
import json, sys
import numpy as np
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.core import EventTriggeredCore
from etc_gym.plants import get_plant
plant = get_plant(sys.argv[1])
core = EventTriggeredCore(plant, EnvConfig.from_kwargs({"scenario": "disturbed"}))
rng = np.random.default_rng(1)
x0 = np.array([plant.initial_state(rng) for _ in range(3)])
batch = core.initial_batch(x0, [np.random.default_rng(s) for s in range(3)])
rows = []
for update in np.random.default_rng(2).random((25, 3)) < 0.3:
    out = core.step(batch, update.astype(np.int64))
    rows.append([out.observation.tobytes().hex(), out.reward.tobytes().hex(), batch.state.tobytes().hex()])
print(json.dumps(rows))
"""


@pytest.mark.slow
@pytest.mark.parametrize("name", ["example2", "mip"])
def test_the_interpreted_step_gives_the_compiled_bits(name, tmp_path):
    """``NUMBA_DISABLE_JIT=1``: CPython runs the very functions numba compiles (the loops, the
    step, the kernels with libm's functions), with the same values."""
    outputs = []
    for disabled in ("0", "1"):
        env = {**os.environ, "NUMBA_DISABLE_JIT": disabled, "ETC_GYM_CACHE": str(tmp_path / disabled)}
        done = subprocess.run(
            [sys.executable, "-c", _INTERPRETED, name], capture_output=True, text=True, env=env, cwd=ROOT, timeout=600
        )
        assert done.returncode == 0, done.stderr[-2000:]
        outputs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    assert outputs[0] == outputs[1]


def test_the_step_s_log10_is_libm_s_to_two_ulp_and_keeps_nan():
    """The observation's logarithm (:func:`etc_gym.envs.step_observation.log10_values`: fdlibm's kernel in plain
    arithmetic) against ``math.log10`` over the features' range, the clipping's ends included."""
    from etc_gym.envs.step_observation import log10_values

    rng = np.random.default_rng(0)
    values = np.concatenate([10 ** rng.uniform(-13, 7, 100_000), [1e-12, 1.0, 10.0, 1e6, 2.0**-40, np.nan, np.inf]])
    out = np.empty_like(values)
    log10_values(values, out)
    finite = np.isfinite(values)
    expected = np.array([math.log10(v) for v in values[finite]])
    ulps = np.abs(out[finite] - expected) / np.spacing(np.abs(expected) + 1e-300)
    assert ulps.max() <= 2.0 and np.mean(ulps == 0) > 0.98
    assert np.isnan(out[np.isnan(values)]).all()
    assert out[np.isposinf(values)][0] > 300  # clipped to LOG_HIGH by the observation
