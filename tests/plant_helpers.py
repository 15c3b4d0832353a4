"""The user plant of the tests (tests/test_custom_plant.py, tests/test_rendering.py): the textbook
center-manifold example ``y' = y z, z' = z + u - y^2`` with ``u = -2 z``, defined as a user would."""

from __future__ import annotations

import sympy as sp

from etc_gym.plants import AnalysisChoices, TaskChoices, define_plant
from etc_gym.plants.numeric import Plant


def textbook_plant(name: str = "textbook_cm", **kw) -> Plant:
    """The textbook plant named ``name`` (``kw`` replaces ``define_plant``'s arguments)."""
    y, z, u = sp.symbols("y z u")
    args = dict(
        states=[y, z],
        inputs=[u],
        vector_field=[y * z, z + u - y**2],
        gains=[[0, -2]],
        domain=0.5,
        analysis=AnalysisChoices(manifold_order=6),
        task=TaskChoices(dt=0.05, horizon=5.0),
    )
    args.update(kw)
    return define_plant(name, **args)
