"""Example 2 of the paper (eq. ``sys_ex2``): a 3-state plant with only approximate manifolds.

    y'  = -y (z1 - 4 z2)
    z1' = z2 + y^2
    z2' = -2 z1 + 3 z2 + u,          u = z1 - 4 z2

The closed-loop stable part has poles ``-0.5 +- 0.866j`` (the paper prints ``+- j0.0866``).  The
center manifold is known only as a series: ``h^a_1 = (y^2, -y^2)``,
``h^a_2 = (y^2, -y^2 - 10 y^4)``, ``h^a_3 = (y^2 - 200 y^6, -y^2 - 10 y^4 - 80 y^6)``; the
reduced dynamics is ``y' = -5 y^3 + O(y^5)``.
"""

from __future__ import annotations

import numpy as np

from etc_gym._lazy import sympy as sp
from etc_gym.plants.spec import PlantSpec
from etc_gym.plants.task import TaskDefaults

__all__ = ["example2_spec", "example2_task", "PAPER_P1", "PAPER_P2"]

PAPER_P1 = np.array([0.04, 0.01, 0.01])
"""The paper's sample initial condition from the set P1 (close to the origin)."""
PAPER_P2 = np.array([0.4, 0.1, 0.1])
"""The paper's sample initial condition from the set P2 (farther away)."""


def _set_around(point: np.ndarray) -> np.ndarray:
    """Ten initial conditions of the same size as ``point``: its sign patterns and scalings.

    The paper names the sets P1 and P2 by one sample each; we use the sample and nine
    deterministic variations of it (documented in docs/paper_notes.md).
    """
    signs = np.array([[1, 1, 1], [-1, 1, 1], [1, -1, 1], [1, 1, -1], [-1, -1, 1]])
    rows = [point * s for s in signs] + [0.8 * point * s for s in signs]
    return np.array(rows)


def _sample(rng: np.random.Generator) -> np.ndarray:
    """Random direction scaled by (0.4, 0.1, 0.1), size uniform in [0.1, 1] (between P1 and P2)."""
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return PAPER_P2 * np.sqrt(3) * direction * rng.uniform(0.1, 1.0)


def example2_task() -> TaskDefaults:
    """The paper's experiment: sigma = 0.03, the sets P1 and P2, 20 s; checks every 2 ms."""
    return TaskDefaults(
        dt=0.002,
        horizon=20.0,
        initial_sets={
            "paper": np.array([PAPER_P1, PAPER_P2]),
            "paper_p1": _set_around(PAPER_P1),
            "paper_p2": _set_around(PAPER_P2),
        },
        reference_set="paper",
        sample_initial_state=_sample,
        reference_sigma=0.03,
        s_f=0.5,
    )


def example2_spec() -> PlantSpec:
    """The symbolic plant of Example 2 with the paper's controller ``u = [1 -4] z``."""
    y, z1, z2, u = sp.symbols("y z1 z2 u")
    return PlantSpec(
        name="example2",
        states=(y, z1, z2),
        inputs=(u,),
        vector_field=sp.Matrix([-y * (z1 - 4 * z2), z2 + y**2, -2 * z1 + 3 * z2 + u]),
        controller=sp.Matrix([z1 - 4 * z2]),
        domain_low=(-1.0, -1.0, -1.0),
        domain_high=(1.0, 1.0, 1.0),
        observation_bound=(2.0, 2.0, 2.0),
        manifold_order=2,
        state_labels=("y", "z1", "z2"),
        description="Example 2 (sys_ex2): approximate center manifolds h^a_1..h^a_3, reduced dynamics -5 y^3.",
    )
