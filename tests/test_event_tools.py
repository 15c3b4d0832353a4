"""The event-level environments in the tools RL users run: keywords, rendering, action masks.

* ``render_mode`` as every Gymnasium env takes it; unknown keywords a ``TypeError``; the headless
  ``"human"`` mode is not declared (so the env checker stays quiet) but works.
* A frame shows the hold just taken at every check instant: the frame's history is the per-check
  environment's trajectory, bit for bit, its update ticks at the updates; ``RecordVideo`` writes
  one frame per decision (counted in the mp4).
* ``action_masks()`` marks exactly the holds the shield would cut short: stepping every hold from
  the same state, the masked ones are the forced ones; ``MaskablePPO`` trains on it and its holds
  are never cut.
* SB3's ``make_vec_env`` (``DummyVecEnv``, ``SubprocVecEnv`` started by spawn) on an Events id;
  ``make_sb3_vec_env`` points to the event-level builder.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

from etc_gym.envs.display import declared_render_modes
from etc_gym.envs.etc_env import EventTriggeredEnv
from etc_gym.envs.event_env import EventLevelEnv, EventLevelVectorEnv
from etc_gym.envs.event_frames import frame_window
from etc_gym.errors import InvalidInputError, UnknownKeywordError
from etc_gym.plants import get_plant

EX1 = get_plant("example1")
EVENTS_ID = "etc_gym:etc_gym/CenterManifoldExample1-Events-v0"


@pytest.fixture
def headless(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)


# -- keywords and render modes ---------------------------------------------------------------------
@pytest.mark.parametrize("env_id", [EVENTS_ID, "etc_gym:etc_gym/CenterManifoldExample1-v0"])
def test_an_unknown_keyword_is_a_type_error_that_names_what_is_allowed(env_id):
    with pytest.raises(TypeError, match=r"unknown environment setting\(s\) \['colour'\]; allowed: \[.*'dt'") as caught:
        gym.make(env_id, colour="red")
    assert isinstance(caught.value, UnknownKeywordError) and isinstance(caught.value, ValueError)
    assert "\n" not in str(caught.value)


@pytest.mark.parametrize("mode", [None, "rgb_array", "human"])
def test_events_ids_take_every_render_mode(mode, headless):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gym.make(EVENTS_ID, render_mode=mode, horizon=1.0)
        env.reset(seed=0)
        env.step(3)
    assert env.render_mode == mode and env.metadata["render_fps"] > 0
    shown = [str(w.message) for w in caught if "cannot open a window" in str(w.message)]
    assert len(shown) == (1 if mode == "human" else 0)  # headless "human": one warning, nothing shown
    assert env.metadata["render_modes"] == (["human", "rgb_array"] if mode == "human" else ["rgb_array"])
    env.close()
    with pytest.raises(AssertionError, match="Render mode: ansi"):
        EventLevelEnv("example1", render_mode="ansi")


def test_human_is_declared_only_where_a_window_can_open(monkeypatch):
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.delenv("MPLBACKEND", raising=False)
    assert declared_render_modes() == ["human", "rgb_array"]
    monkeypatch.setenv("MPLBACKEND", "Agg")
    assert declared_render_modes() == ["rgb_array"] and declared_render_modes("human") == ["human", "rgb_array"]
    monkeypatch.delenv("MPLBACKEND")
    monkeypatch.delenv("DISPLAY")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    for env in (EventLevelEnv("example1"), EventTriggeredEnv("example1"), EventLevelVectorEnv("example1", 2)):
        assert env.metadata["render_modes"] == ["rgb_array"]


# -- frames ---------------------------------------------------------------------------------------------
def test_a_frame_shows_every_check_of_the_holds_as_the_per_check_env_ran_them():
    """No shield, holds of 37 periods: the frame's history is the per-check env's trajectory under
    updates every 37 periods, bit for bit, with its ticks at those updates."""
    horizon, period = 1.0, 37
    per_check = EventTriggeredEnv(EX1, horizon=horizon)
    x0 = EX1.initial_set("reference")[0]
    per_check.reset(seed=0, options={"initial_state": x0})
    states = [x0.copy()]
    for k in range(int(np.ceil(horizon / EX1.task.dt - 1e-9))):
        per_check.step(int(k % period == 0))
        states.append(per_check.state)
    env = EventLevelEnv(EX1, holds=[period], shield_rho=None, horizon=horizon, render_mode="rgb_array")
    env.reset(seed=0, options={"initial_state": x0})
    done, decisions = False, 0
    while not done:
        _, _, terminated, truncated, info = env.step(0)
        decisions += 1
        done = terminated or truncated
        assert env.render().shape == (500, 800, 3)
        t, x, _, threshold, updated = env.vector.render_history().arrays()
        checks = len(t) - 1  # the samples: every check instant so far, now included
        assert np.array_equal(x, np.array(states[: checks + 1]))  # bit for bit
        assert np.flatnonzero(updated).tolist() == list(range(0, checks, period))
        assert checks - np.flatnonzero(updated)[-1] == info["hold"]  # the hold just taken: last tick to now
        assert np.all(threshold > 0)
    assert decisions == int(np.ceil(len(states) / period))


def test_the_default_window_holds_the_longest_hold_so_far():
    assert [frame_window(s) for s in (0.01, 2.0, 2.01, 7.0, 11.0, 49.0, 51.0)] == [2, 2, 5, 10, 20, 50, 100]
    env = EventLevelEnv(EX1, render_mode="rgb_array", horizon=12.0)
    env.reset(seed=0)
    longest = 0
    for action in (22, 0, 10, 14):
        _, _, _, _, info = env.step(action)
        longest = max(longest, info["hold"])
        history = env.vector.render_history()
        assert history.window >= longest * EX1.task.dt
        assert history.window == pytest.approx(frame_window(1.1 * longest * EX1.task.dt), abs=EX1.task.dt)


def test_record_video_writes_one_frame_per_decision(tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo
    from moviepy import VideoFileClip

    env = RecordVideo(
        gym.make(EVENTS_ID, render_mode="rgb_array", horizon=4.0),
        str(tmp_path / "videos"),
        episode_trigger=lambda e: e == 0,
    )
    env.reset(seed=0)
    decisions, done = 0, False
    while not done:
        _, _, terminated, truncated, _ = env.step(env.action_space.n - 1)
        decisions += 1
        done = terminated or truncated
    frames = len(env.recorded_frames)
    env.close()
    (video,) = (tmp_path / "videos").glob("*.mp4")
    with VideoFileClip(str(video)) as clip:
        written = clip.n_frames
        assert clip.fps == env.metadata["render_fps"] and tuple(clip.size) == (800, 500)
    assert frames == written == decisions + 1  # the reset's frame and one per decision
    assert video.stat().st_size > 10_000


# -- action masks ---------------------------------------------------------------------------------------
def _same_state_rows(hold_mode: str, decisions_before: int) -> EventLevelVectorEnv:
    """One row per action, all at the same state (the same start and the same actions so far)."""
    probe = EventLevelVectorEnv(EX1, num_envs=1, hold_mode=hold_mode)
    rows = int(probe.single_action_space.n)
    env = EventLevelVectorEnv(EX1, num_envs=rows, hold_mode=hold_mode)
    env.reset(seed=0, options={"initial_set": "paper", "index": 3})
    for _ in range(decisions_before):  # the longest hold the mask allows, in every row
        masks = env.action_masks()
        assert (masks == masks[0]).all()
        env.step(np.full(rows, np.flatnonzero(masks[0])[-1]))
    return env


@pytest.mark.parametrize("hold_mode", ["steps", "fraction"])
@pytest.mark.parametrize("decisions_before", [0, 4])
def test_the_mask_is_the_set_of_holds_the_shield_leaves_whole(hold_mode, decisions_before):
    env = _same_state_rows(hold_mode, decisions_before)
    mask = env.action_masks()[0]
    actions = np.arange(env.num_envs)
    holds = env._holds[0].copy()
    _, _, terminated, truncated, info = env.step(actions)  # row a holds action a's hold
    assert not terminated.any() and not truncated.any()
    assert np.array_equal(info["forced"], ~mask)  # masked exactly where the shield cut the hold
    assert np.array_equal(info["hold"][mask], holds[mask])  # an allowed hold is held in full
    if hold_mode == "steps":  # holds up to half the horizon: the shield cuts the long ones
        assert 0 < mask.sum() < mask.size


def test_masks_of_a_vector_env_predict_the_shields_cuts_row_by_row():
    env = EventLevelVectorEnv(EX1, num_envs=6, horizon=4.0)
    env.reset(seed=5)
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(25):
        masks = env.action_masks()
        assert masks.shape == (6, env.single_action_space.n) and masks.dtype == bool
        assert np.array_equal(masks, env.action_masks())  # computed once per decision
        live = ~env._ended
        actions = rng.integers(0, env.single_action_space.n, 6)
        _, _, _, _, info = env.step(actions)
        allowed = masks[np.arange(6), actions]
        assert np.array_equal(info["forced"][live], ~allowed[live])
        checked += int(live.sum())
    assert checked > 100
    unshielded = EventLevelVectorEnv(EX1, num_envs=2, shield_rho=None)
    unshielded.reset(seed=0)
    assert unshielded.action_masks().all()  # without a shield nothing is cut


def test_single_env_masks_and_their_errors():
    env = EventLevelEnv(EX1, horizon=2.0)
    with pytest.raises(RuntimeError, match=r"call reset\(\) before action_masks\(\)"):
        env.action_masks()
    env.reset(seed=0)
    mask = env.action_masks()
    assert mask.shape == (env.action_space.n,) and mask[0]
    _, _, _, _, info = env.step(int(np.flatnonzero(mask)[-1]))
    assert not info["forced"]


def test_maskable_ppo_trains_and_its_holds_are_never_cut():
    pytest.importorskip("sb3_contrib")
    import torch
    from sb3_contrib import MaskablePPO
    from sb3_contrib.common.maskable.utils import get_action_masks

    from etc_gym.agents import make_event_training_env

    torch.set_num_threads(1)
    venv = make_event_training_env(EX1, 4, seed=0, horizon=4.0)
    model = MaskablePPO(
        "MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=2, seed=0, device="cpu", policy_kwargs={"net_arch": [16]}
    )
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(256)
    assert any(not torch.equal(a, b) for a, b in zip(before, model.policy.parameters()))  # it trained
    obs = venv.reset()
    decisions = forced = 0
    for _ in range(20):
        masks = get_action_masks(venv)
        assert masks.shape == (4, venv.action_space.n) and np.array_equal(masks, venv.action_masks())
        actions, _ = model.predict(obs, action_masks=masks, deterministic=False)
        assert masks[np.arange(4), actions].all()
        obs, _, _, infos = venv.step(actions)
        decisions += len(infos)
        forced += sum(info["forced"] for info in infos)
    assert decisions == 80 and forced == 0


# -- SB3 -----------------------------------------------------------------------------------------------
def test_make_vec_env_builds_events_envs_with_rgb_array():
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env(EVENTS_ID, n_envs=2, seed=0, env_kwargs={"horizon": 2.0})
    assert venv.render_mode == "rgb_array"  # SB3 asked for rgb_array and got it (no fallback)
    venv.reset()
    _, rewards, _, infos = venv.step(np.array([3, 5]))
    assert rewards.shape == (2,) and {"hold", "forced"} <= set(infos[0])
    assert np.stack(venv.env_method("action_masks")).shape == (2, venv.action_space.n)
    assert venv.render().shape == (1000, 800, 3)  # the two frames, tiled
    venv.close()


@pytest.mark.slow
def test_make_vec_env_with_spawned_subprocesses():
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    kwargs = {"n_envs": 2, "seed": 0, "env_kwargs": {"horizon": 2.0}}
    spawned = make_vec_env(EVENTS_ID, vec_env_cls=SubprocVecEnv, vec_env_kwargs={"start_method": "spawn"}, **kwargs)
    dummy = make_vec_env(EVENTS_ID, vec_env_cls=DummyVecEnv, **kwargs)
    try:
        assert np.array_equal(spawned.reset(), dummy.reset())
        longest = int(dummy.action_space.n) - 1
        for actions in ([3, 5], [longest, 0], [10, 10]):
            a, b = spawned.step(np.array(actions)), dummy.step(np.array(actions))
            assert np.array_equal(a[0], b[0]) and np.array_equal(a[1].astype(np.float32), b[1])
        assert np.array_equal(np.stack(spawned.env_method("action_masks")), np.stack(dummy.env_method("action_masks")))
        assert spawned.get_images()[0].shape == (500, 800, 3)
    finally:
        spawned.close()
        dummy.close()


def test_make_sb3_vec_env_points_to_the_event_level_builder():
    from etc_gym.envs.sb3_adapter import make_sb3_vec_env

    with pytest.raises(
        InvalidInputError, match=r"is an event-level id .*etc_gym\.agents\.make_event_training_env"
    ) as caught:
        make_sb3_vec_env(EVENTS_ID, 2)
    assert "\n" not in str(caught.value)


# -- sizes bounded before work ---------------------------------------------------------------------
def test_the_number_of_holds_is_bounded_at_its_edge():
    """1024 actions are taken, 1025 refused in one line (with a count, or as a list of holds or
    fractions), before any array of that size is made."""
    from etc_gym.envs.event_grid import MAX_HOLD_CHOICES

    assert MAX_HOLD_CHOICES == 1024
    holds = list(range(1, MAX_HOLD_CHOICES + 1))
    assert EventLevelVectorEnv("example1", num_envs=1, holds=holds, horizon=5.0).single_action_space.n == 1024
    fractions = list(np.linspace(1e-3, 1.0, MAX_HOLD_CHOICES))
    env = EventLevelVectorEnv("example1", num_envs=1, hold_mode="fraction", fractions=fractions, horizon=1.0)
    assert env.single_action_space.n == 1024
    with pytest.raises(InvalidInputError, match=r"^holds has 1,025 entries; an event-level env takes at most 1024$"):
        EventLevelVectorEnv("example1", num_envs=1, holds=[*holds, 1025], horizon=5.0)
    with pytest.raises(InvalidInputError, match=r"^fractions has 1,025 entries"):
        EventLevelVectorEnv("example1", num_envs=1, hold_mode="fraction", fractions=[*fractions, 1.0])
    for mode in ("steps", "fraction"):
        with pytest.raises(InvalidInputError, match=r"hold_count\) must be an integer in \[1, 1024\], got 1000000000$"):
            EventLevelVectorEnv("example1", num_envs=1, hold_mode=mode, hold_count=10**9)
    message = ""
    try:
        EventLevelVectorEnv("example1", num_envs=1, holds=[5] * 1000)  # not increasing: a long list in the message
    except InvalidInputError as error:
        message = str(error)
    assert "increasing" in message and len(message) < 400


def test_a_render_window_is_bounded_by_the_history_a_frame_keeps():
    """A render window of at most a million check periods is taken (by both env kinds), a longer one
    refused at construction, before the history's buffers are allocated; infinity and NaN too."""
    from etc_gym.envs.history import MAX_HISTORY_STEPS, EpisodeHistory

    dt = EX1.task.dt
    limit = MAX_HISTORY_STEPS * dt
    assert EpisodeHistory(2, dt, window=limit).capacity == MAX_HISTORY_STEPS + 1
    for window in (limit * 1.001, 1e300, float("inf"), float("nan")):
        with pytest.raises(InvalidInputError):
            EpisodeHistory(2, dt, window=window)
        with pytest.raises(InvalidInputError, match="render"):
            EventTriggeredEnv("example1", render_mode="rgb_array", render_window=window)
        with pytest.raises(InvalidInputError, match="render_window"):
            EventLevelEnv("example1", render_mode="rgb_array", render_window=window)
    with pytest.raises(InvalidInputError, match=r"from 2 to 1,000,001 samples, got 1000002"):
        EpisodeHistory(2, dt, window_steps=MAX_HISTORY_STEPS + 2)
    env = EventLevelEnv("example1", render_mode="rgb_array", render_window=limit, horizon=1.0)
    env.reset(seed=0)
    assert env.vector.render_history().capacity == MAX_HISTORY_STEPS + 1
