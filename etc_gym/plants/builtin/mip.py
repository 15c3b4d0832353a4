"""Example 3 of the paper: the Mobile Inverted Pendulum robot (eq. ``lin_model1``).

States ``x = (tanh(x sin th - y cos th), tanh(x cos th + y sin th), alpha, alpha', v, th')`` with
``x1, x2`` in ``(-1, 1)``.  The equations are those of ``shared/REFERENCE.md`` section 3 (a
Lagrange derivation; the printed ones differ in terms that vanish in the linearization), with
its default constants; the controller is the paper's ``part_control``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from etc_gym._lazy import sympy as sp
from etc_gym.errors import InvalidInputError
from etc_gym.plants.builtin import BuiltinPlant
from etc_gym.plants.spec import PlantSpec
from etc_gym.plants.task import TaskDefaults

__all__ = [
    "PLANT",
    "PPO",
    "PPO_EVENTS",
    "mip_spec",
    "mip_task",
    "MIP_CONSTANTS",
    "PART_CONTROL_GAINS",
    "pose_to_state",
    "paper_initial_states",
]

MIP_CONSTANTS: dict[str, float] = {
    "b1": 0.321653,  # Ixx - Izz + Mb l^2   [kg m^2]
    "b2": 0.340403,  # Iyy + Mb l^2         [kg m^2]
    "b3": 6.506509,  # Mb + 2 Mw + 2 Iwa/r^2 [kg]
    "b4": 0.171467,  # Izz + 2 Iwd + 2 d^2 (Mw + Iwa/r^2) [kg m^2]
    "b5": 0.789560,  # Mb l                 [kg m]
    "b": 0.2,  # half axle length d [m]
    "r": 0.25,  # wheel radius [m]
    "a_g": 9.81,  # gravity [m/s^2]
}
"""Default robot constants (REFERENCE.md section 3); they reproduce the paper's linearization."""

PART_CONTROL_GAINS = np.array(
    [
        [0.0, 0.1091, 7.0089, 1.0014, 0.4302, 0.0],
        [-0.09645, 0.0, 0.0, 0.0, 0.0, -0.1929],
    ]
)
"""The paper's controller ``part_control``: ``u = PART_CONTROL_GAINS @ x``."""


def pose_to_state(x: float, y: float, theta: float) -> np.ndarray:
    """MIP state at rest and upright at planar pose ``(x, y, theta)``."""
    return np.array(
        [
            math.tanh(x * math.sin(theta) - y * math.cos(theta)),
            math.tanh(x * math.cos(theta) + y * math.sin(theta)),
            0.0,
            0.0,
            0.0,
            0.0,
        ]
    )


def paper_initial_states() -> np.ndarray:
    """The paper's start ``(x, y, theta) = (2, 2, pi/2)``, upright and at rest."""
    return pose_to_state(2.0, 2.0, math.pi / 2)[None, :]


def _circle_states() -> np.ndarray:
    """Ten poses at the paper's distance 2 sqrt(2) m, angles 2 pi k / 10, heading pi/2.

    The paper uses "ten initial conditions inside a circle of radius 3 m" without listing them;
    this deterministic set is our choice (docs/paper_notes.md).
    """
    radius = 2 * math.sqrt(2)
    rows = [
        pose_to_state(radius * math.cos(2 * math.pi * k / 10), radius * math.sin(2 * math.pi * k / 10), math.pi / 2)
        for k in range(10)
    ]
    return np.array(rows)


def _sample(rng: np.random.Generator) -> np.ndarray:
    """Position uniform in the disc of radius 3 m, heading uniform, upright and at rest."""
    radius = 3.0 * math.sqrt(rng.uniform(0.0, 1.0))
    angle = rng.uniform(0.0, 2 * math.pi)
    heading = rng.uniform(0.0, 2 * math.pi)
    return pose_to_state(radius * math.cos(angle), radius * math.sin(angle), heading)


def mip_task() -> TaskDefaults:
    """The paper's experiment: sigma = 1e-4 (s_f = 0.5), start (2, 2, pi/2), 50 s; checks every 2 ms."""
    return TaskDefaults(
        dt=0.002,
        horizon=50.0,
        initial_sets={"paper": paper_initial_states(), "paper_circle": _circle_states()},
        reference_set="paper",
        sample_initial_state=_sample,
        reference_sigma=1e-4,
        s_f=0.5,
        # The robust planner's window is 4000 checks (8 s) and the robot's holds grow long after its
        # transient: trying every allowed instant costs about 0.13 s per decision (549 updates from
        # the paper's start over 50 s); every stride-th of 64 about 11 ms (609 updates), measured on
        # a loaded 2-core machine (docs/certified.md).
        planner_candidates=64,
    )


def mip_spec(**constants: float) -> PlantSpec:
    """The symbolic MIP robot with the paper's controller; keyword arguments override constants."""
    unknown = set(constants) - set(MIP_CONSTANTS)
    if unknown:
        raise InvalidInputError(f"unknown MIP constants {sorted(unknown)}; allowed: {sorted(MIP_CONSTANTS)}")
    c = {**MIP_CONSTANTS, **constants}
    b1, b2, b3, b4, b5, b, r, a_g = (sp.Float(c[name], 17) for name in ("b1", "b2", "b3", "b4", "b5", "b", "r", "a_g"))
    x1, x2, x3, x4, x5, x6 = xs = sp.symbols("x1:7")
    u1, u2 = us = sp.symbols("u1 u2")
    m1 = 2 * (b2 * b3 - b5**2 * sp.cos(x3) ** 2)
    m2 = b4 + b1 * sp.sin(x3) ** 2
    f = sp.Matrix(
        [
            (1 - x1**2) * sp.atanh(x2) * x6,
            (1 - x2**2) * (-sp.atanh(x1) * x6 + x5),
            x4,
            (sp.sin(2 * x3) * ((b1 * b3 - b5**2) * x6**2 - b5**2 * x4**2) + 2 * b3 * b5 * a_g * sp.sin(x3)) / m1
            - 2 * (b3 * r + b5 * sp.cos(x3)) / (r * m1) * u1,
            (
                sp.sin(2 * x3) * (-b1 * b5 * sp.cos(x3) * x6**2 - b5**2 * a_g)
                + 2 * b2 * b5 * sp.sin(x3) * (x4**2 + x6**2)
            )
            / m1
            + 2 * (b2 + b5 * r * sp.cos(x3)) / (r * m1) * u1,
            (-b1 * sp.sin(2 * x3) * x4 * x6 - b5 * sp.sin(x3) * x5 * x6) / m2 + b / (r * m2) * u2,
        ]
    )
    gains = sp.Matrix(
        PART_CONTROL_GAINS.shape[0], PART_CONTROL_GAINS.shape[1], [sp.Float(g, 17) for g in PART_CONTROL_GAINS.ravel()]
    )
    return PlantSpec(
        name="mip",
        states=xs,
        inputs=us,
        vector_field=f,
        controller=gains * sp.Matrix(xs),
        domain_low=(-1.0, -1.0, -math.pi / 2, -20.0, -10.0, -20.0),
        domain_high=(1.0, 1.0, math.pi / 2, 20.0, 10.0, 20.0),
        observation_bound=(1.5, 1.5, 2.0, 40.0, 20.0, 40.0),
        manifold_order=3,
        parameters=c,
        rebuild=mip_spec,
        state_labels=("x1=tanh(lateral)", "x2=tanh(longitudinal)", "pitch", "pitch rate", "velocity", "yaw rate"),
        description="Mobile Inverted Pendulum robot (lin_model1) under the paper's controller part_control.",
    )


# -- PPO training settings (etc_gym.agents.hyperparams.PPOHyperparams keywords) -------------------
# PPO hyperparameters for the Mobile Inverted Pendulum robot (6 states, eq. ``lin_model1``).
#
# Scale (measured from the paper's start and 6 random starts, 50 s, dt = 2 ms): always-update
# makes 25000 updates with ``J`` about 13.5; the paper's rule at the paper's sigma = 1e-4 updates
# at almost every check instant (about 24800 updates).  Episodes are long (25000 steps), so
# training uses a coarser check period and shorter episodes.

PPO: dict[str, Any] = dict(
    total_timesteps=600_000,
    update_cost=0.01,
    train_env={
        # 10x the plant's 2 ms: the closed-loop time constants are 0.5-2 s.
        "dt": 0.02,
        # 20 s episodes (1000 decisions) from the plant's initial distribution (upright, at rest,
        # within 3 m): the approach to the origin, where most of J is made, happens in them.
        "horizon": 20.0,
        # J per 20 ms is ~5e-3 at the start: with state_cost 3 one update is worth less than a
        # training period of state cost.
        "state_cost": 3.0,
        "failure_penalty": 10.0,
        # The holding error |x(t_i) - x|^2 dt priced: without it PPO held the input through the
        # approach (the state cost barely notices) and was dominated by time-triggered control
        # at its own rate on D (0.012 against 2.9e-4 over 5 seeds).  Scale, measured over 20 s
        # from 64 starts: periodic updates every 4 / 8 training periods accumulate 0.004 / 0.014
        # of |e|^2 dt per episode for 2.5 / 1.25 of update cost, so 300 makes a period near 4-8
        # (80-160 ms) the break-even and lets events come where the state moves fastest.
        # Seed 0: 790 updates, D 6.3e-5 against 1.6e-4 for time-triggered at its rate (1000: 973
        # updates, D 5.5e-5 against 1.1e-4).
        "error_cost": 300.0,
    },
    n_envs=16,
    n_steps=256,
    batch_size=1024,
    n_epochs=4,
    learning_rate=3e-4,
    # 1 / (1 - gamma) = 100 steps of 20 ms = 2 s.
    gamma=0.99,
    gae_lambda=0.95,
    ent_coef=0.0,
    net_arch=(64, 64),
    normalize_observation=True,
    normalize_reward=True,
    # A validation run is 25000 lockstep steps: evaluate rarely.
    eval_freq=200_000,
    checkpoint_freq=50_000,
    n_validation_states=4,
    n_test_states=6,
    notes="dt 20 ms / 20 s episodes for training; evaluation at the plant's 2 ms / 50 s.",
)

PPO_EVENTS: dict[str, Any] = dict(
    decisions="event",
    # The MIP's approach forces an update at most check periods (holding and updating both let V
    # grow there, and the shield updates): about 800 of the best-known schedule's updates over 50 s
    # are forced, so an episode is ~1000 decisions of which ~200 are choices.
    total_timesteps=200_000,
    update_cost=1.0,
    shield_rho=0.0,
    hold_mode="fraction",
    lookahead=True,
    # Holds of at most 5 s: the certified holds near the origin are below 2 s (measured from the
    # reference start).
    max_hold=5.0,
    train_env={
        "dt": 0.002,
        # 20 s episodes (the approach and the first seconds near the origin) for more episodes
        # per budget; evaluation runs the plant's 50 s.
        "horizon": 20.0,
        # J per second is ~10x Example 1's at the start: a small weight keeps it from dominating.
        "state_cost": 1.0,
        "failure_penalty": 100.0,
    },
    n_envs=16,
    n_steps=256,
    batch_size=1024,
    n_epochs=4,
    learning_rate=3e-4,
    gamma=0.999,
    gae_lambda=0.95,
    ent_coef=0.01,
    net_arch=(64, 64),
    normalize_observation=True,
    normalize_reward=True,
    eval_freq=50_000,
    checkpoint_freq=25_000,
    n_validation_states=4,
    n_test_states=6,
    notes="event level: one decision per update (a fraction of the certified hold), behind the shield, 2 ms / 20 s.",
)

PLANT = BuiltinPlant(
    name="mip",
    env_name="MobileInvertedPendulum",
    spec=mip_spec,
    task=mip_task,
    ppo=PPO,
    ppo_events=PPO_EVENTS,
    renderer="etc_gym.envs.rendering_mip:MipRenderer",
)
"""The MIP's declaration: what the registry, the ids, the hyperparameters and the renderer read."""
