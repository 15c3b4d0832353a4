"""Analytic triggering rules of the paper as SB3-style policies.

    >>> from etc_gym.plants import get_plant
    >>> from etc_gym.baselines import make_rule, RULES
    >>> rule = make_rule("sigma_sf", get_plant("example1"))          # the paper's rule, sigma = 1/16
    >>> rule = make_rule("sigma_sf", get_plant("example2"), manifold="approximate", order=4)
    >>> rule = make_rule("time_triggered", get_plant("example1"), period=0.03)
    >>> import numpy as np
    >>> actions, _ = rule.predict(np.zeros((4, rule.codec.dim)))     # (B, d) observations -> (B,)
    >>> actions.shape
    (4,)

Names (:data:`RULES`), their parameters and monitoring (from :data:`RULE_CLASSES`, the registry
of :mod:`etc_gym.baselines.registry`: each rule class registers itself with :func:`register_rule`):

:class:`Shield` (:mod:`etc_gym.baselines.shield`) wraps any policy with the certificate
``V(t + dt) <= V(t) - rho (V(t) - V_cont(t + dt))``: ``Shield(policy, plant, rho=0.0)``.

``sigma=None`` is the plant's reference value (``plant.reference_sigma``: the paper's for its
plants), ``sigma="bound"``
the admissible bound of the rule's proposition.  See :mod:`etc_gym.baselines.rules`.
"""

from __future__ import annotations

import importlib
import pkgutil
from typing import Any

from etc_gym.baselines.certified import DynamicSigmaSF, GreedyCertified, dynamic_gain
from etc_gym.baselines.liss import LissConstants, estimate_liss_constants
from etc_gym.baselines.nominal import certificate
from etc_gym.baselines.planner import CertifiedPlanner, HoldTrigger
from etc_gym.baselines.quantities import Quantities
from etc_gym.baselines.registry import (
    CHECK_INSTANTS,
    RULE_CLASSES,
    register_rule,
    rule_parameters,
    rules_table,
    takes_rho,
    unregister_rule,
)
from etc_gym.baselines.rules import (
    MANIFOLD_CHOICES,
    AlwaysUpdate,
    Imp2,
    NeverUpdate,
    RemarkProp3,
    SigmaSF,
    ThresholdRule,
    TimeTriggered,
    Trig4,
    Trig4Simple,
    TriggeringRule,
)
from etc_gym.baselines.schedules import ScheduledTrigger, search_schedules
from etc_gym.baselines.shield import Shield
from etc_gym.envs.rollouts import CertifiedModel, ShieldError, check_rho
from etc_gym.errors import InvalidInputError
from etc_gym.plants.numeric import Plant

__all__ = [
    "RULES",
    "RULE_CLASSES",
    "make_rule",
    "register_rule",
    "unregister_rule",
    "discover",
    "rule_parameters",
    "takes_rho",
    "rules_table",
    "Quantities",
    "TriggeringRule",
    "ThresholdRule",
    "Trig4Simple",
    "SigmaSF",
    "RemarkProp3",
    "Imp2",
    "Trig4",
    "TimeTriggered",
    "AlwaysUpdate",
    "NeverUpdate",
    "MANIFOLD_CHOICES",
    "CHECK_INSTANTS",
    "Shield",
    "ShieldError",
    "GreedyCertified",
    "DynamicSigmaSF",
    "CertifiedPlanner",
    "HoldTrigger",
    "CertifiedModel",
    "ScheduledTrigger",
    "search_schedules",
    "certificate",
    "check_rho",
    "dynamic_gain",
    "LissConstants",
    "estimate_liss_constants",
]


def discover() -> tuple[str, ...]:
    """Import every module of this package not yet imported (each registers the rules it defines),
    in name order, and return the names of every registered rule (also the new :data:`RULES`).

    Runs when the package is imported; call it again after adding a folder to ``__path__``.
    """
    global RULES
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda i: i.name):
        if not info.name.startswith("_"):
            importlib.import_module(f"{__name__}.{info.name}")
    RULES = tuple(RULE_CLASSES)
    return RULES


RULES: tuple[str, ...] = discover()
"""Names accepted by :func:`make_rule`: the rules of etc-gym (a rule registered later, e.g. in a
module of your own, is in :data:`RULE_CLASSES` and :func:`make_rule` takes it too)."""

if __doc__:
    __doc__ = __doc__.replace("\n\n:class:`Shield`", "\n\n" + rules_table() + "\n\n:class:`Shield`", 1)


def make_rule(name: str, plant: Plant, **params: Any) -> TriggeringRule:
    """The triggering rule called ``name`` for ``plant``.

    :raises ValueError: for an unknown rule name (listing the known ones) or bad parameters.
    """
    if name not in RULE_CLASSES:
        raise InvalidInputError(f"unknown triggering rule {name!r}; known rules: {list(RULE_CLASSES)}")
    cls = RULE_CLASSES[name]
    try:
        return cls(plant, **params)
    except TypeError as exc:
        if "unexpected keyword" in str(exc) or "missing" in str(exc):
            raise InvalidInputError(f"bad parameters for rule {name!r}: {exc}") from exc
        raise
