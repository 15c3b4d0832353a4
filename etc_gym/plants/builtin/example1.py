"""Example 1 of the paper (eq. ``example_1_origin``): a 2-state plant with an exact center manifold.

    y' = -y v
    v' = v + u + y^2 - 2 v^2,        u = -2 v

The closed loop has the exact center manifold ``v = y^2`` and reduced dynamics ``y' = -y^3``.
The paper's validity set is ``S_1 = {|y| <= 1/sqrt(6), |w| <= 1/6}``, where its bounds
``|N_1| <= |w|/sqrt(6)`` and ``|N_2| <= |w|/6`` hold; leaving it ends an episode.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from etc_gym._lazy import sympy as sp
from etc_gym.plants.builtin import BuiltinPlant
from etc_gym.plants.spec import PlantSpec
from etc_gym.plants.task import TaskDefaults

__all__ = ["PLANT", "PPO", "PPO_EVENTS", "IMITATION", "example1_spec", "example1_task", "paper_initial_states"]


def paper_initial_states() -> np.ndarray:
    """The paper's ten initial conditions ``0.1 (cos(2 pi k / 10), sin(2 pi k / 10))``."""
    angles = 2 * np.pi * np.arange(10) / 10
    return 0.1 * np.stack([np.cos(angles), np.sin(angles)], axis=-1)


def _sample(rng: np.random.Generator) -> np.ndarray:
    """Uniform angle, radius uniform in [0.05, 0.15] (the paper's circle has radius 0.1)."""
    angle = rng.uniform(0.0, 2 * np.pi)
    radius = rng.uniform(0.05, 0.15)
    return radius * np.array([np.cos(angle), np.sin(angle)])


def _exact_manifold(ys: tuple[sp.Symbol, ...]) -> sp.Matrix:
    """The exact center manifold ``v = y^2``."""
    return sp.Matrix([ys[0] ** 2])


def example1_task() -> TaskDefaults:
    """The paper's experiment: sigma = 1/16 (s_f = 3/4), ten starts, 25 s; checks every 3 ms."""
    return TaskDefaults(
        dt=0.003,
        horizon=25.0,
        initial_sets={"paper": paper_initial_states()},
        reference_set="paper",
        sample_initial_state=_sample,
        reference_sigma=1 / 16,
        s_f=0.75,
    )


def example1_spec() -> PlantSpec:
    """The symbolic plant of Example 1 with the paper's controller ``u = -2 v``."""
    y, v, u = sp.symbols("y v u")
    return PlantSpec(
        name="example1",
        states=(y, v),
        inputs=(u,),
        vector_field=sp.Matrix([-y * v, v + u + y**2 - 2 * v**2]),
        controller=sp.Matrix([-2 * v]),
        domain_low=(-0.41, -0.34),
        domain_high=(0.41, 0.34),
        yw_domain=(1 / math.sqrt(6), 1 / 6),
        observation_bound=(1.0, 1.0),
        exact_manifold=_exact_manifold,
        # The paper's V = |y| + |w| is P = 1; with A_K = -1 that is Q = 2.
        lyapunov_q=((2.0,),),
        manifold_order=2,
        state_labels=("y", "v"),
        description="Example 1 (example_1_origin): exact center manifold v = y^2, reduced dynamics y' = -y^3.",
    )


# -- PPO training settings (etc_gym.agents.hyperparams.PPOHyperparams keywords) -------------------
# PPO hyperparameters for Example 1 (eq. ``example_1_origin``, 2 states, exact manifold ``v = y^2``).
#
# Scale of the problem (measured on the paper's ten initial states, 25 s, dt = 3 ms):
# always-update makes 8334 updates with ``J = int |x|^2 dt`` about 0.1 per episode; the paper's
# rule (``sigma_sf``, sigma = 1/16) about 580 updates; time-triggered control stays stable up to
# periods near 1 s (the unstable mode ``v' = v + u`` with ``u = -2 v(t_i)`` held is stable for
# periods below ln 3 s), so the target (at most half the paper's updates, ``J`` within 10 %)
# leaves room for a learned trigger.

PPO: dict[str, Any] = dict(
    # Measured: 92 s of training on an idle machine (~6500 steps/s, 16 batched envs), 12.7 min with
    # the machine loaded ~6x.  The validation curve plateaus at ~24 updates per episode after
    # 300k steps (a 1.5M-step run stayed at 23.8-24.1), so more steps buy nothing here.
    total_timesteps=600_000,
    # Reward scale: an update costs update_cost; the state term state_cost * int |x|^2 dt is
    # ~1.5e-4 per 15 ms at |x| = 0.1 with state_cost = 1, so one update at 0.01 would be worth
    # ~1 s of state cost and PPO learns hold times beyond 1 s with J up to 3x always-update
    # (measured, state_cost 1 and 10).  state_cost = 100 makes one update worth ~0.7 training
    # check periods of state cost: the learned hold times drop to ~1 s with J within a few %.
    update_cost=0.01,
    train_env={
        # Training uses a 5x coarser check period: the decisions that matter are hold times
        # of 0.1-1 s, i.e. 7-70 decisions at 15 ms instead of 33-330 at 3 ms, so credit
        # assignment is easier and each simulated second costs 5x fewer steps.  The trigger
        # acts on physical quantities (state, error, time since update, log features), so it
        # runs at the plant's 3 ms check period in evaluation.
        "dt": 0.015,
        # Short episodes (10 s instead of 25 s) from the plant's initial distribution (radius
        # 0.05-0.15) cover the states of a 25 s run: the center direction decays only as
        # y' = -y^3.  Truncation is bootstrapped by SB3 (not treated as termination).
        "horizon": 10.0,
        "state_cost": 100.0,
        # A failure (leaving S_1) costs as much as 1000 updates.
        "failure_penalty": 10.0,
    },
    n_envs=16,
    n_steps=256,
    batch_size=1024,
    n_epochs=4,
    learning_rate=3e-4,
    # Effective horizon 1 / (1 - gamma) = 100 steps of 15 ms = 1.5 s: longer than the useful
    # hold times and than the ~3 s it takes a held input to lose the state.
    gamma=0.99,
    gae_lambda=0.95,
    ent_coef=0.0,
    net_arch=(64, 64),
    # Raw states and errors live at 1e-3..1e-1 while the log features live at -12..0; running
    # mean/std normalization puts every entry on the same scale.  Rewards are normalized too
    # (the returns are ~1e-2 in raw units).
    normalize_observation=True,
    normalize_reward=True,
    # Each validation run is 8 episodes of 25 s at 3 ms (8334 lockstep steps, several seconds).
    eval_freq=100_000,
    checkpoint_freq=50_000,
    n_validation_states=8,
    n_test_states=10,
    notes="dt 15 ms / 10 s episodes for training; evaluation at the plant's 3 ms / 25 s.",
)

PPO_EVENTS: dict[str, Any] = dict(
    decisions="event",
    # One decision per update: an episode of 25 s is 7-25 decisions (the best-known certified
    # schedules need about 7, the greedy certified rule about 20), so 100k decisions are some
    # 5000 episodes.
    total_timesteps=100_000,
    # Updates are what is counted: one costs 1, in the reward's own unit.
    update_cost=1.0,
    shield_rho=0.0,
    # An action is a fraction of the certified hold (the greedy rule's hold from the update's
    # state, at most half the horizon): 1 is greedy, less updates earlier; 16 fractions from 0.02.
    hold_mode="fraction",
    # The agent also sees what each fraction leads to: the certified hold after the next update
    # (log10, one per action).  Without it PPO learned the greedy rule (19.9 updates against the
    # best-known schedule's 7): the gain lies in a precise update instant shortly before the
    # certified hold ends (the next hold from there ranging from 0.7 s to 11 s), which the state
    # at the update does not show.
    lookahead=True,
    train_env={
        # The plant's own check period and the paper's horizon: the trigger is used as trained.
        "dt": 0.003,
        "horizon": 25.0,
        # J = int |x|^2 dt is about 0.1 per episode: with state_cost 10 it weighs about one
        # update, enough to keep the state from lingering.
        "state_cost": 10.0,
        "failure_penalty": 100.0,
    },
    n_envs=16,
    n_steps=64,
    batch_size=256,
    n_epochs=10,
    learning_rate=3e-4,
    # The discount is per decision: close to 1, so that a policy of many short holds does not
    # look as cheap as one of few long ones (with 0.95 PPO learned holds of one check period).
    gamma=0.999,
    gae_lambda=0.95,
    ent_coef=0.01,
    net_arch=(64, 64),
    normalize_observation=True,
    normalize_reward=True,
    eval_freq=20_000,
    checkpoint_freq=10_000,
    n_validation_states=8,
    n_test_states=10,
    notes="event level: one decision per update (how long to hold), behind the shield, at 3 ms / 25 s.",
)

# Learning the event-level trigger from a planner (etc_gym.agents.imitation.train_imitation;
# etc_gym.agents.hyperparams.imitation.ImitationSettings keywords). Measured (docs/imitation.md,
# benchmarks/imitation.py): this recipe needs 8.9 updates from the 20 'in' starts against the
# robust planner's 8.4 (paired ratio 1.06 [0.98, 1.15], five seeds), greedy's 19.8.
IMITATION: dict[str, Any] = dict(
    # The expert: the robust receding-horizon planner on the exact model (no ensemble, one
    # integrator), the limit row of the certified tables.
    expert="robust_planner",
    expert_settings={"copies": 0, "fine_integrator": False},
    # 200 episodes: about 2,100 labelled decisions, 1-2 min of planning on a loaded 2-core machine.
    episodes=200,
    # The clone: 200 passes of cross-entropy, Adam 1e-3, minibatches of 256 (it matches about half
    # of the labels exactly; most misses are a neighbouring hold of the dense grid).
    epochs=200,
    batch_size=256,
    learning_rate=1e-3,
    value_epochs=100,
    finetune=True,
    ppo=dict(
        PPO_EVENTS,
        # 40 holds dense at the certified hold's end, where the planner updates (a quarter exactly
        # 0..9 check periods before it); today's 16 log-spaced fractions jump from 0.77 to 1.
        hold_grid="edge",
        hold_count=40,
        # ... and each chosen hold moved, within 16 check periods, to the instant whose reach (the
        # hold plus the certified hold after the next update) is longest. The same networks
        # evaluated without it need 14-94 updates (the next certified hold changes within a check
        # period near the end of the certified hold, finer than the grid); with 16, clone + PPO
        # needed 8.9-9.7 on three seeds, with 32 8.3-19.1, at twice the decision's cost.
        refine=16,
        # The certified hold from the update's state as a feature; the lookahead features of
        # PPO_EVENTS are kept (without them the clone matched a third of the labels; clones needed
        # 41 updates, clone + PPO 18, means over three seeds).
        certified_feature=True,
        # PPO starts from the clone: a small step size, no entropy bonus (the clone is already
        # sharp), rewards unscaled (the value network is fitted to the clone's raw returns).
        total_timesteps=20_000,
        learning_rate=1e-4,
        ent_coef=0.0,
        n_epochs=4,
        clip_range=0.1,
        normalize_reward=False,
        eval_freq=5_000,
        checkpoint_freq=5_000,
        notes="event level, learned from the planner (clone, then PPO), behind the shield, at 3 ms / 25 s.",
    ),
)

PLANT = BuiltinPlant(
    name="example1",
    env_name="CenterManifoldExample1",
    spec=example1_spec,
    task=example1_task,
    ppo=PPO,
    ppo_events=PPO_EVENTS,
    imitation=IMITATION,
)
"""Example 1's declaration: what the registry, the ids, the hyperparameters and the renderer read."""
