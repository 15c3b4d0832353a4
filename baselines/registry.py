"""The registry of triggering rules: each rule class declares itself and registers here.

A rule is one class, decorated with :func:`register_rule`.  What the rest of etc-gym needs to know
about it is read from the class:

* :attr:`~etc_gym.baselines.rules.TriggeringRule.name`: the name :func:`etc_gym.baselines.make_rule`
  takes;
* its parameters: the keywords of its ``__init__`` after ``plant`` (:func:`rule_parameters`);
  a rule whose parameters include ``rho`` is set by a certificate rather than a threshold
  (:func:`takes_rho`: the sweep's ``certified_rhos`` apply to it);
* :attr:`~etc_gym.baselines.rules.TriggeringRule.monitoring`: how continuous monitoring runs it;
* for a threshold rule (:class:`~etc_gym.baselines.rules.ThresholdRule`), its triggering
  condition, written once in terms of the norms of :class:`~etc_gym.baselines.quantities.Quantities`:
  the array path and the compiled one of :mod:`etc_gym.evaluation.fast_events` both evaluate it;
* any admissible threshold: its :meth:`~etc_gym.baselines.rules.ThresholdRule.sigma_bound`
  (``sigma="bound"``).

:data:`RULE_CLASSES` (name -> class, in registration order) is what :func:`make_rule`, the
package's ``RULES``, the sweep's grid and the rules table of the documentation
(:func:`rules_table`) read.  :mod:`etc_gym.baselines` imports every module of its package, so a
rule in a new module there is registered with the others (``docs/tutorials/add_a_rule.md``).
"""

from __future__ import annotations

import inspect
from typing import Any, TypeVar

from etc_gym.errors import InvalidInputError, InvalidTypeError
from etc_gym.protocols import Trigger

__all__ = [
    "CHECK_INSTANTS",
    "MONITORING_KINDS",
    "RULE_CLASSES",
    "register_rule",
    "unregister_rule",
    "rule_parameters",
    "takes_rho",
    "rules_table",
]

MONITORING_KINDS = ("event", "periodic", "continuous", "never", "check_instants")
"""What a rule's ``monitoring`` may say: the zero crossings of its triggering function
(``"event"``), every ``period`` seconds, the continuous controller, no update after ``t_0``, or
decisions at check instants only (refused by continuous monitoring)."""

CHECK_INSTANTS = "check_instants"
"""The ``monitoring`` of rules that decide only at check instants (refused by continuous monitoring)."""

RULE_CLASSES: dict[str, type[Any]] = {}
"""Every registered rule class by name, in registration order (the order of definition in
:mod:`etc_gym.baselines`)."""

RuleClass = TypeVar("RuleClass", bound=type)


def register_rule(cls: RuleClass) -> RuleClass:
    """Class decorator: make ``cls`` known to :func:`etc_gym.baselines.make_rule` by ``cls.name``.

    Registering the same class again (a module reloaded) replaces the entry.

    The registry sits below the rules it registers, so it checks what it reads rather than the
    base class: a class with the SB3 ``predict`` (:class:`etc_gym.protocols.Trigger`; every
    :class:`~etc_gym.baselines.rules.TriggeringRule` has it), its own ``name``, a ``monitoring``
    and an ``__init__`` that takes the plant first.

    :raises TypeError: ``cls`` is not a class with ``predict`` (a
        :class:`~etc_gym.baselines.rules.TriggeringRule` subclass), or its ``__init__`` does not
        take the plant first.
    :raises ValueError: a name that is not an identifier, one taken by another rule, or a
        ``monitoring`` outside :data:`MONITORING_KINDS`.
    """
    if not (isinstance(cls, type) and issubclass(cls, Trigger)):
        raise InvalidTypeError(
            f"register_rule decorates rule classes (TriggeringRule subclasses, with predict), got {cls!r}"
        )
    name = cls.__dict__.get("name")
    if not isinstance(name, str) or not name.isidentifier():
        raise InvalidInputError(f"{cls.__qualname__} must set its own name (an identifier), got {name!r}")
    monitoring = getattr(cls, "monitoring", None)
    if monitoring not in MONITORING_KINDS:
        raise InvalidInputError(f"{name}: monitoring must be one of {MONITORING_KINDS}, got {monitoring!r}")
    params = list(inspect.signature(cls.__init__).parameters)
    if len(params) < 2 or params[1] != "plant":
        raise InvalidTypeError(f"{name}: __init__ must take the plant as its first argument, as make_rule passes it")
    known = RULE_CLASSES.get(name)
    if known is not None and (known.__module__, known.__qualname__) != (cls.__module__, cls.__qualname__):
        raise InvalidInputError(f"rule name {name!r} is taken by {known.__module__}.{known.__qualname__}")
    RULE_CLASSES[name] = cls
    return cls


def unregister_rule(name: str) -> None:
    """Forget the rule called ``name`` (e.g. one a test registered).

    :raises KeyError: no rule has that name.
    """
    if name not in RULE_CLASSES:
        raise KeyError(f"no rule is registered as {name!r}; registered: {list(RULE_CLASSES)}")
    del RULE_CLASSES[name]


def rule_parameters(cls: type[Any]) -> tuple[str, ...]:
    """The keyword parameters of a rule class (its ``__init__``'s, after ``plant``)."""
    params = list(inspect.signature(cls.__init__).parameters.values())[2:]
    return tuple(p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY))


def takes_rho(cls: type[Any]) -> bool:
    """Whether the rule is set by a certificate's ``rho`` (it has a ``rho`` parameter)."""
    return "rho" in rule_parameters(cls)


def _summary(cls: type[Any]) -> str:
    doc = inspect.getdoc(cls) or ""
    return " ".join(doc.split("\n\n", 1)[0].split())


def rules_table() -> str:
    """An reStructuredText table of the registered rules: name, parameters, monitoring, summary."""
    rows = [
        (
            f"``{name}``",
            ", ".join(f"``{p}``" for p in rule_parameters(cls)) or "(none)",
            cls.monitoring,
            _summary(cls),
        )
        for name, cls in RULE_CLASSES.items()
    ]
    header = ("rule", "parameters", "monitoring", "what it does")
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    rule = "  ".join("=" * w for w in widths)
    lines = [rule, "  ".join(h.ljust(w) for h, w in zip(header, widths)).rstrip(), rule]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in rows]
    lines.append(rule)
    return "\n".join(lines)
