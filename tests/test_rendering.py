"""Rendering: every id draws rgb_array frames of a fixed shape, Gymnasium's errors and checkers,
user plants, the vector env's sub-env 0, RecordVideo, and nothing recorded without a render mode."""

from __future__ import annotations

import pickle
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from plant_helpers import textbook_plant

import etc_gym
from etc_gym.envs import EventTriggeredEnv, EventTriggeredVectorEnv
from etc_gym.envs.history import EpisodeHistory
from etc_gym.envs.registration import ID_FAMILIES, register_plant, unregister_plant
from etc_gym.envs.rendering import Renderer

SHAPES = {"mip": (620, 1000, 3)}
"""Frame shapes of the plants with a drawing of their own; every other plant's is the generic one."""
GENERIC_SHAPE = (500, 800, 3)
EXAMPLE1_ID = ID_FAMILIES["paper"].env_id("example1")


def _frames(env, n_steps: int, every: int) -> list[np.ndarray]:
    frames = [env.render()]
    for k in range(n_steps):
        _, _, terminated, truncated, _ = env.step(int(k % 10 == 9))
        if terminated or truncated:
            env.reset()
        if k % every == every - 1:
            frames.append(env.render())
    return frames


@pytest.mark.slow
@pytest.mark.parametrize("env_id", [*etc_gym.ENV_IDS, *etc_gym.TRAIN_ENV_IDS])
def test_every_id_renders_frames_of_a_fixed_shape(env_id):
    env = gym.make(env_id, render_mode="rgb_array", horizon=0.3)  # episodes end: frames across a reset
    env.reset(seed=0)
    frames = _frames(env, 300, 25)
    shape = SHAPES.get({**etc_gym.PLANT_OF_ID, **etc_gym.TRAIN_PLANT_OF_ID}[env_id], GENERIC_SHAPE)
    assert {f.shape for f in frames} == {shape}
    assert all(f.dtype == np.uint8 for f in frames)
    assert not np.array_equal(frames[1], frames[2])  # the picture moves
    env.close()


@pytest.mark.parametrize("maker", ["make", "class"])
def test_unknown_render_mode_raises_gymnasiums_assertion(maker):
    with pytest.raises(
        AssertionError, match=r"unsupported render mode. Render mode: ansi, modes: \['human', 'rgb_array'\]"
    ):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # gym.make's own "not in the possible render_modes" warning
            if maker == "make":
                gym.make(EXAMPLE1_ID, render_mode="ansi")
            else:
                EventTriggeredEnv("example1", render_mode="ansi")
    with pytest.raises(AssertionError, match="Render mode: ansi"):
        EventTriggeredVectorEnv("example1", num_envs=2, render_mode="ansi")


def test_unrendered_env_records_nothing_and_warns_on_render():
    env = gym.make(EXAMPLE1_ID)
    env.reset(seed=0)
    env.step(1)
    assert env.unwrapped._history is None and env.unwrapped._renderer is None
    with pytest.warns(UserWarning, match="without specifying any render mode"):
        assert env.render() is None
    # every mode is accepted (the class's metadata); the env declares "human" only where a window can open
    assert type(env.unwrapped).metadata["render_modes"] == ["human", "rgb_array"]
    from etc_gym.envs.display import display_problem

    declared = ["rgb_array"] if display_problem() is not None else ["human", "rgb_array"]
    assert env.metadata["render_modes"] == declared and env.metadata["render_fps"] == 30


def test_unrendered_env_does_not_import_matplotlib():
    code = (
        "import sys, gymnasium as gym, etc_gym\n"
        "env = gym.make('etc_gym/CenterManifoldExample1-v0'); env.reset(seed=0); env.step(1)\n"
        "v = gym.make_vec('etc_gym/CenterManifoldExample1-v0', num_envs=2, vectorization_mode='vector_entry_point')\n"
        "v.reset(seed=0); v.step([1, 0])\n"
        "print('matplotlib' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_env_checker_with_render_check(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)  # "human" without a display warns and shows nothing
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    env = gym.make(EXAMPLE1_ID, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        check_env(env.unwrapped)  # also makes one env per declared render mode and renders it
    env.close()


def test_user_plant_renders():
    plant = textbook_plant("render_textbook_cm")
    env_id = register_plant(plant)
    try:
        env = gym.make(env_id, render_mode="rgb_array")
        env.reset(seed=0)
        frames = _frames(env, 40, 10)
        assert {f.shape for f in frames} == {(500, 800, 3)}
        env.close()
        env = EventTriggeredEnv(plant, render_mode="rgb_array")  # the object, no id
        env.reset(seed=1)
        assert env.render().shape == (500, 800, 3)
    finally:
        unregister_plant(env_id)


def test_vector_env_renders_sub_env_0_across_autoresets():
    v = gym.make_vec(
        EXAMPLE1_ID, num_envs=3, vectorization_mode="vector_entry_point", render_mode="rgb_array", horizon=0.1
    )
    v.reset(seed=0)
    single = gym.make(EXAMPLE1_ID, render_mode="rgb_array", horizon=0.1)
    single.reset(seed=0)
    for _ in range(5):
        v.step(np.ones(3, dtype=np.int64))
        single.step(1)
    for a, b in zip(v._history.arrays(), single.unwrapped._history.arrays()):
        assert np.allclose(a, b)  # sub-env 0's history is the single env's
    for _ in range(35):  # the episode ends after 34 steps; the next step resets sub-env 0
        v.step(np.ones(3, dtype=np.int64))
    frames = v.render()
    assert isinstance(frames, list) and len(frames) == 1 and frames[0].shape == (500, 800, 3)
    t, x, *_ = v._history.arrays()
    assert len(t) == 6 and t[0] == 0.0 and np.allclose(x[-1], v.unwrapped.state[0])
    v.close()


def test_rendering_env_pickles_mid_episode():
    env = EventTriggeredEnv("example1", render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(5):
        env.step(1)
    first = env.render()
    clone = pickle.loads(pickle.dumps(env))
    assert np.array_equal(clone.render(), first)


def test_human_without_display_warns_once(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if not sys.platform.startswith("linux"):
        pytest.skip("display detection by environment variables is Linux-only")
    env = EventTriggeredEnv("example1", render_mode="human")
    with pytest.warns(RuntimeWarning, match="cannot open a window"):
        env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.step(1)  # warns only once
    env.close()


def test_record_video_writes_a_file(tmp_path):
    pytest.importorskip("moviepy", reason="RecordVideo's encoder: pip install 'etc-gym[render]'")
    from gymnasium.wrappers import RecordVideo

    env = RecordVideo(
        gym.make(EXAMPLE1_ID, render_mode="rgb_array", horizon=0.5),
        video_folder=str(tmp_path / "videos"),
        episode_trigger=lambda _: True,
    )
    env.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(1)
        done = terminated or truncated
    env.close()
    files = list((tmp_path / "videos").glob("*.mp4"))
    assert len(files) == 1 and files[0].stat().st_size > 1000


def test_history_ring_buffer_order_and_capacity():
    h = EpisodeHistory(3, 0.1, window=1.0)
    assert h.capacity == 11 and len(h) == 0
    for k in range(25):
        h.append(k * 0.1, np.full(3, k), k, 2 * k, k % 2 == 0)
    t, x, ev, thr, upd = h.arrays()
    assert len(h) == 11 and np.allclose(t, np.arange(14, 25) * 0.1) and np.all(x[:, 0] == np.arange(14, 25))
    assert np.all(thr == 2 * ev) and list(upd[:2]) == [True, False]
    h.clear()
    assert len(h) == 0 and h.arrays()[0].size == 0


@pytest.mark.parametrize("kind,labels", [("generic", ("y", "v")), ("mip", tuple(f"x{i}" for i in range(1, 7)))])
def test_cached_and_partial_redraws_equal_a_full_redraw(kind, labels):
    def filled(scale: float) -> EpisodeHistory:
        h = EpisodeHistory(len(labels), 0.01, window=2.0)
        for k in range(700):
            t = k * 0.01
            x = np.clip(scale * np.exp(-t) * np.arange(1, len(labels) + 1) / 10, -0.99, 0.99)
            h.append(t, x, 1e-4 * (k % 7), 1e-3 * np.exp(-t), k % 7 == 0)
        return h

    r = Renderer(labels, 0.01, plant_kind=kind, width=641, height=401)
    assert r.render_rgb(EpisodeHistory(len(labels), 0.01)).shape == (402, 642, 3)  # empty; even sizes
    after_empty = r.render_rgb(filled(1.0))  # every limit changes
    r._bg = None
    assert np.array_equal(after_empty, r.render_rgb(filled(1.0)))
    r = Renderer(labels, 0.01, plant_kind=kind)
    r.render_rgb(filled(1.0))
    frame = r.render_rgb(filled(1.0))  # the cached background
    r._bg = None
    assert np.array_equal(r.render_rgb(filled(1.0)), frame)
    full_before = r.full_draws
    partial = r.render_rgb(filled(8.0))  # new y limits, same time axis: a partial redraw (generic)
    if kind == "generic":
        assert r.full_draws == full_before and r.partial_draws >= 1
    else:  # the MIP layout redraws everything when a limit changes
        assert r.full_draws == full_before + 1 and r.partial_draws == 0
    r._bg = None
    assert np.array_equal(r.render_rgb(filled(8.0)), partial)
    r.close()
