"""Example 1 of the paper (eq. ``example_1_origin``): a 2-state plant with an exact center manifold.

    y' = -y v
    v' = v + u + y^2 - 2 v^2,        u = -2 v

The closed loop has the exact center manifold ``v = y^2`` and reduced dynamics ``y' = -y^3``.
The paper's validity set is ``S_1 = {|y| <= 1/sqrt(6), |w| <= 1/6}``, where its bounds
``|N_1| <= |w|/sqrt(6)`` and ``|N_2| <= |w|/6`` hold; leaving it ends an episode.
"""

from __future__ import annotations

import math

import numpy as np

from etc_gym._lazy import sympy as sp
from etc_gym.plants.spec import PlantSpec
from etc_gym.plants.task import TaskDefaults

__all__ = ["example1_spec", "example1_task", "paper_initial_states"]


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
