"""Learning an event-level trigger from a planner: expert data, cloning, the new action grid.

* The expert's labels are actions of the event-level env: on a grid of every hold they are the
  planner's own holds, and the env's episode has the update instants of the planner's own
  per-check episode; replayed in a fresh env, the labels give the recorded episode bit for bit.
* Cloning on a fixed dataset is deterministic under a seed; a clone saved and loaded acts as the
  one in memory; the edge grid and the refinement are what their docstrings say, checked against
  brute force on the model.
* Bad experts, empty data and bad settings are refused with one line.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from etc_gym.agents import load_trigger
from etc_gym.agents.events import EventLevelTrigger, event_env_settings, event_trigger_from_metadata
from etc_gym.agents.expert import ExpertDataset, ExpertError, collect_expert_data, label_actions, make_expert
from etc_gym.agents.hyperparams import imitation_settings_for
from etc_gym.agents.hyperparams.imitation import ImitationSettings
from etc_gym.agents.imitation import Normalization, clone_policy, clone_trigger, imitation_plan, new_policy
from etc_gym.baselines import make_rule
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.event_env import EventLevelEnv, EventLevelVectorEnv
from etc_gym.envs.event_grid import edge_choices, fraction_holds
from etc_gym.envs.event_inputs import refine_holds
from etc_gym.evaluation import evaluate
from etc_gym.plants import get_plant

EX1 = get_plant("example1")
HORIZON = 3.0
LONGEST = int(round(0.5 * HORIZON / EX1.task.dt))


@pytest.fixture(scope="module")
def expert():
    return make_expert("robust_planner", EX1, copies=0, fine_integrator=False, lookahead=1.0)


@pytest.fixture(scope="module")
def edge_settings():
    """The learner's env of the plant's imitation settings, on a short horizon."""
    hp = imitation_settings_for(EX1).ppo
    return {**event_env_settings(hp), "horizon": HORIZON}


@pytest.fixture(scope="module")
def edge_data(expert, edge_settings):
    return collect_expert_data(EX1, expert, edge_settings, 3, seed=0, progress=False)


def test_labels_on_a_grid_of_every_hold_are_the_planners_own_episode():
    """A planner whose window reaches the episode's end never re-plans without an update, and a grid
    of every hold up to the episode's length holds each of its holds exactly."""
    expert = make_expert("robust_planner", EX1, lookahead=HORIZON, config=EnvConfig(horizon=HORIZON))
    steps = round(HORIZON / EX1.task.dt)
    settings = {"holds": np.arange(1, steps + 1), "max_hold": HORIZON, "horizon": HORIZON}
    data = collect_expert_data(EX1, expert, settings, 2, seed=0, progress=False)
    assert np.array_equal(data.holds, data.expert_holds)  # every hold is on the grid: labels are exact
    starts = np.array([e["start"] for e in data.info["episodes"]])
    own = evaluate(expert, starts, config=EnvConfig(horizon=HORIZON), reference=False, deviation=False)
    for k, record in enumerate(own.records):
        taken = data.taken[data.episodes == k]
        instants = np.concatenate([[0], np.cumsum(taken)[:-1]])
        assert np.rint(record.event_times / EX1.task.dt).astype(int).tolist() == instants.tolist()
        assert taken.sum() == round(HORIZON / EX1.task.dt)


def test_labels_replayed_in_a_fresh_env_give_the_recorded_episode(edge_data, edge_settings):
    env = EventLevelEnv(EX1, **edge_settings)
    for k, episode in enumerate(edge_data.info["episodes"]):
        rows = np.flatnonzero(edge_data.episodes == k)
        obs, _ = env.reset(options={"initial_state": np.array(episode["start"])})
        for i, row in enumerate(rows):
            assert obs.tobytes() == edge_data.observations[row].tobytes()
            assert env.vector.decision_observations[0].tobytes() == edge_data.raw_observations[row].tobytes()
            obs, reward, terminated, truncated, info = env.step(int(edge_data.actions[row]))
            assert reward == edge_data.rewards[row] and info["hold"] == edge_data.taken[row]
            assert (terminated or truncated) == (i == rows.size - 1)


def test_a_label_is_the_action_of_the_nearest_hold_ties_to_the_shorter():
    table = np.array([[1, 4, 10, 20], [1, 4, 10, 20]])
    assert label_actions(table, np.array([7, 16])).tolist() == [1, 3]  # 7: 3 from 4, 3 from 10 -> the shorter
    assert label_actions(table, np.array([10, 100])).tolist() == [2, 3]


def test_cloning_is_deterministic_under_a_seed_and_the_clone_fits_its_labels(edge_data, edge_settings):
    venv = EventLevelVectorEnv(EX1, num_envs=1, **edge_settings)
    hp = imitation_settings_for(EX1).ppo
    norm = Normalization.of(edge_data.observations)
    obs = norm.apply(edge_data.observations)

    def fitted(seed: int) -> tuple[dict, dict]:
        policy = new_policy(hp, venv.single_observation_space, venv.single_action_space, seed)
        fit = clone_policy(policy, obs, edge_data.actions, epochs=300, learning_rate=3e-3, seed=seed)
        return policy.state_dict(), fit

    first, fit = fitted(1)
    again, _ = fitted(1)
    other, _ = fitted(2)
    assert all(torch.equal(first[k], again[k]) for k in first)
    assert not all(torch.equal(first[k], other[k]) for k in first)
    assert fit["accuracy"] > 0.9  # a few dozen decisions are learned by heart


def test_a_cloned_trigger_saved_and_loaded_acts_the_same(tmp_path, edge_data, edge_settings):
    venv = EventLevelVectorEnv(EX1, num_envs=1, **edge_settings)
    settings = imitation_settings_for(EX1)
    hp = settings.ppo
    norm = Normalization.of(edge_data.observations)
    policy = new_policy(hp, venv.single_observation_space, venv.single_action_space, 0)
    clone_policy(policy, norm.apply(edge_data.observations), edge_data.actions, epochs=5, seed=0)
    from etc_gym.agents.events import event_metadata

    meta = {"plant": EX1.name, "train_dt": EX1.task.dt, "shield_rho": 0.0, **event_metadata(hp, venv)}
    clone = clone_trigger(policy, EX1, norm, meta)
    in_memory = event_trigger_from_metadata(clone)
    loaded = load_trigger(clone.save(tmp_path / "clone.zip"))
    assert isinstance(loaded, EventLevelTrigger)
    assert loaded.refine == hp.refine and loaded.certified_feature and np.array_equal(loaded.offsets, in_memory.offsets)
    raw = edge_data.raw_observations
    assert np.array_equal(
        loaded.trigger.action_probabilities(edge_data.observations), clone.action_probabilities(edge_data.observations)
    )
    assert np.array_equal(loaded.choose_holds(raw)[0], in_memory.choose_holds(raw)[0])
    seen = edge_data.observations  # the deterministic path's forward pass picks the most probable action
    assert np.array_equal(
        np.argmax(loaded.trigger.action_logits(seen), axis=1), np.argmax(clone.action_probabilities(seen), axis=1)
    )
    starts = np.array([e["start"] for e in edge_data.info["episodes"]])
    config = EnvConfig(horizon=HORIZON)
    a = evaluate(in_memory, starts, config=config, reference=False, deviation=False)
    b = evaluate(loaded, starts, config=config, reference=False, deviation=False)
    assert [r.event_times.tolist() for r in a.records] == [r.event_times.tolist() for r in b.records]


def test_the_triggers_decision_along_one_path_is_that_of_the_env_functions_with_fewer_rollouts(
    edge_data, edge_settings
):
    """The learned trigger computes its features, network and refinement along one held trajectory:
    the holds and the episodes of ``decision_inputs`` + arg-max + ``refine_holds``, with fewer
    certified-hold rollouts."""
    from etc_gym.agents.events import event_metadata
    from etc_gym.envs.event_env import decision_inputs

    venv = EventLevelVectorEnv(EX1, num_envs=1, **edge_settings)
    hp = imitation_settings_for(EX1).ppo
    assert hp.lookahead and hp.refine and hp.hold_mode == "fraction"
    norm = Normalization.of(edge_data.observations)
    policy = new_policy(hp, venv.single_observation_space, venv.single_action_space, 0)
    clone_policy(policy, norm.apply(edge_data.observations), edge_data.actions, epochs=5, seed=0)
    meta = {"plant": EX1.name, "train_dt": EX1.task.dt, "shield_rho": 0.0, **event_metadata(hp, venv)}
    fused = event_trigger_from_metadata(clone_trigger(policy, EX1, norm, meta))
    generic = event_trigger_from_metadata(clone_trigger(policy, EX1, norm, meta))

    def by_the_env_functions(observation, deterministic=True, trigger=generic):
        seen, holds = decision_inputs(trigger, np.asarray(observation))
        picks = np.argmax(trigger.trigger.action_logits(seen), axis=1)
        chosen = refine_holds(trigger, np.asarray(observation), holds[np.arange(picks.size), picks])
        return chosen, np.zeros(picks.size, dtype=bool)

    generic.choose_holds = by_the_env_functions
    rolled = {}
    for name, trigger in (("fused", fused), ("generic", generic)):
        rolled[name] = 0
        inner = trigger.model.certified_holds

        def counted(x, window, inner=inner, name=name):
            rolled[name] += len(x)
            return inner(x, window)

        trigger.model.certified_holds = counted
    raw = edge_data.raw_observations
    assert np.array_equal(fused.choose_holds(raw)[0], generic.choose_holds(raw)[0])
    for row in raw:  # one decision at a time, as in an episode
        assert fused.choose_holds(row[None])[0].tolist() == generic.choose_holds(row[None])[0].tolist()
    assert rolled["fused"] < rolled["generic"]
    starts = np.array([e["start"] for e in edge_data.info["episodes"]])
    config = EnvConfig(horizon=HORIZON)
    a = evaluate(fused, starts, config=config, reference=False, deviation=False)
    b = evaluate(generic, starts, config=config, reference=False, deviation=False)
    assert [r.event_times.tolist() for r in a.records] == [r.event_times.tolist() for r in b.records]


def test_the_edge_grid_holds_the_certified_hold_and_its_last_check_periods():
    fractions, offsets = edge_choices(40)
    assert fractions.size == offsets.size == 40
    top = offsets[fractions == 1.0]
    assert top.tolist() == list(range(top.size - 1, -1, -1))  # m - 9, ..., m - 1, m
    holds = fraction_holds(fractions, offsets, np.array([4000]))[0]
    assert np.all(np.diff(holds) > 0) and holds[-1] == 4000
    env = EventLevelVectorEnv(EX1, num_envs=1, hold_mode="fraction", hold_grid="edge", hold_count=40, horizon=HORIZON)
    assert env.single_action_space.n == 40 and np.array_equal(env.offsets, offsets)


def test_refinement_picks_the_longest_reach_within_its_window():
    """Against brute force: the model stepped by hand from the update, the certified hold after an
    update at every instant of the window, the latest longest reach."""
    env = EventLevelVectorEnv(EX1, num_envs=1, hold_mode="fraction", hold_grid="edge", hold_count=16, refine=12)
    model = env.model
    for x in EX1.initial_set("paper")[:3]:
        obs = np.concatenate([x, np.zeros(EX1.n + 4)]).astype(np.float32)[None, :]
        state = obs[:, : EX1.n].astype(float)
        m = int(model.certified_holds(state, env.longest_hold)[0])
        for chosen in (max(1, m - 30), m):
            u = model.control(state)
            walk, best, best_j = state, -1, -1
            for j in range(1, m + 1):
                walk, _ = model.step(walk, u)
                if abs(j - chosen) <= env.refine:
                    reach = j + int(model.certified_holds(walk, env.longest_hold)[0])
                    if reach >= best:
                        best, best_j = reach, j
            assert refine_holds(env, obs, np.array([chosen])).tolist() == [best_j]


def test_bad_experts_data_and_settings_are_refused_with_one_line(edge_settings):
    def one_line(caught) -> None:
        assert "\n" not in str(caught.value) and len(str(caught.value)) < 300

    with pytest.raises(ExpertError, match="not a hold trigger") as caught:
        make_expert("greedy_certified", EX1)
    one_line(caught)
    with pytest.raises(ExpertError, match="hold trigger") as caught:
        collect_expert_data(EX1, make_rule("greedy_certified", EX1), edge_settings, 1, progress=False)
    one_line(caught)
    with pytest.raises(ExpertError, match="not a hold trigger"):
        imitation_plan(EX1, "sigma_sf")
    with pytest.raises(ExpertError, match="empty") as caught:
        ExpertDataset.empty(10, 8).check(4)
    one_line(caught)
    with pytest.raises(ExpertError, match="at least one"):
        clone_policy(object(), np.zeros((0, 3)), np.zeros(0, dtype=int))
    with pytest.raises(ExpertError, match="episodes"):
        collect_expert_data(EX1, make_expert("robust_planner", EX1, copies=0), edge_settings, 0, progress=False)
    hp = imitation_settings_for(EX1).ppo
    with pytest.raises(ValueError, match="decisions='event'") as caught:
        ImitationSettings(plant="example1", ppo=hp.with_overrides(decisions="check"))
    one_line(caught)
    with pytest.raises(ValueError, match="hold_grid"):
        hp.with_overrides(hold_grid="fine")
    with pytest.raises(ValueError, match="offsets"):
        EventLevelVectorEnv(EX1, num_envs=1, hold_mode="fraction", fractions=[0.5, 1.0], offsets=[0, -1])


def test_every_plant_declaring_imitation_settings_gives_valid_ones():
    from etc_gym.plants.builtin import builtin_plants

    for name in builtin_plants():
        plant = get_plant(name)
        settings = imitation_settings_for(plant)
        assert settings.ppo.decisions == "event" and settings.plant == name
        assert imitation_plan(plant, "none") is None
        assert imitation_plan(plant, "planner", episodes=3).episodes == 3


def test_the_command_line_refuses_an_expert_that_is_not_a_hold_trigger_before_any_work(tmp_path, monkeypatch, capsys):
    from etc_gym import cli

    monkeypatch.chdir(tmp_path)
    assert cli.main(["train", "--decisions", "event", "--imitate", "greedy_certified", "--out", "X"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "not a hold trigger" in err and err.count("\n") == 1
    assert not (tmp_path / "X").exists()


def test_the_command_line_parses_event_decisions_learned_from_the_planner():
    from etc_gym.cli import parse_train_args

    args = parse_train_args(["--decisions", "event", "--imitate", "planner", "--imitation-episodes", "7"])
    assert (args.decisions, args.imitate, args.imitation_episodes) == ("event", "planner", 7)
    plan = imitation_plan(EX1, args.imitate, args.imitation_episodes, 1234)
    assert plan.episodes == 7 and plan.ppo.total_timesteps == 1234 and plan.expert == "robust_planner"
