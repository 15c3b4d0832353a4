"""The grid of a sweep: :class:`Trial` (one point, with a stable id) and :func:`expand_grid`."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any, TypedDict

from etc_gym.agents.hyperparams import hyperparams_for
from etc_gym.agents.scenario_mixture import check_training_scenarios
from etc_gym.agents.training import check_run_size
from etc_gym.baselines.registry import RULE_CLASSES, takes_rho
from etc_gym.checks import integer, positive_integer, positive_number, real_number, short_repr
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.scenario import NAMED_SCENARIOS, named_scenario
from etc_gym.errors import InvalidInputError, InvalidTypeError
from etc_gym.plants.numeric import Plant

__all__ = ["KINDS", "EXACT_SCHEDULE", "CERTIFIED_RULES", "Trial", "expand_grid"]


KINDS = ("analytic", "ppo")
"""Trial kinds: an analytic rule at a threshold sigma, or a PPO trigger trained at an update cost."""

EXACT_SCHEDULE = "exact_schedule"
"""The sweep's name of the open-loop certified schedule searched on the exact model from each
evaluation start (:func:`etc_gym.evaluation.search_certified_schedules`, at its default budget):
not a rule, a search, and a diagnostic (its robustness columns show how it breaks under
perturbation); the limit is the rule ``robust_planner``."""

CERTIFIED_RULES = (*(name for name, cls in RULE_CLASSES.items() if takes_rho(cls)), EXACT_SCHEDULE)
"""Analytic triggers set by a certificate ``rho`` instead of a threshold sigma: every registered
rule with a ``rho`` parameter (:func:`etc_gym.baselines.registry.takes_rho`: the greedy certified
rule, the certified planner, the robust planner) and the open-loop exact-model schedule
(:data:`EXACT_SCHEDULE`)."""


class _CommonFields(TypedDict):
    """The :class:`Trial` fields shared by every trial of one plant in :func:`expand_grid`."""

    model: str
    eval_states: int
    horizon: float | None
    eval_scenario: str | None


@dataclass(frozen=True)
class Trial:
    """One point of a sweep: everything needed to run it, and nothing else.

    :param kind: ``"analytic"`` (evaluate ``rule`` at ``sigma``) or ``"ppo"`` (train PPO with
        ``update_cost`` and ``seed`` for ``timesteps`` steps, then evaluate it).
    :param plant: plant name (the plant object itself travels beside the trial, see
        :func:`~etc_gym.experiments.sweep.trials.run_trial`).
    :param model: the plant's :attr:`~etc_gym.plants.numeric.Plant.fingerprint` (its equations
        and manifold order), so two models of the same name never share a record.
    :param seed: training seed (PPO); ``None`` for analytic rules, which are deterministic.
    :param rule: analytic rule name (``etc_gym.baselines.make_rule``); ``None`` for PPO.
    :param sigma: threshold of the analytic rule (absolute value); ``None`` for PPO.
    :param update_cost: reward cost of one update during PPO training; ``None`` for analytic rules.
    :param timesteps: PPO training budget; ``None`` for analytic rules.
    :param eval_states: number of random test states added to the plant's ``"paper"`` set: every
        trial is evaluated on ``etc_gym.agents.comparison_initial_states(plant, eval_states)``, the PPO pipeline's test
        states (never used in training or model selection), so every point of a Pareto plot is
        measured on the same episodes.
    :param horizon: evaluation episode length in seconds (plant default if None); PPO training
        episodes follow the plant's hyperparameter file.
    :param rho: the certificate ``rho`` in ``[0, 1)`` of a rule of :data:`CERTIFIED_RULES` (which
        takes no sigma); None for every other trial.
    :param shield_rho: PPO only: train (and evaluate) behind the Lyapunov shield with this ``rho``
        in ``[0, 1)``; None: unshielded.  ``rho`` and ``shield_rho`` are left out of
        :meth:`to_dict` when None, so trials without them keep the ids they had before.
    :param eval_scenario: the named scenario (:func:`etc_gym.envs.scenario.named_scenario`, the
        plant's magnitudes) the trial is evaluated under; None: nominal.  Part of the id
        (``...-under-<name>``), left out of :meth:`to_dict` when None.
    :param scenarios: PPO only: robust training over these named scenarios (the
        ``train_scenarios`` of :class:`etc_gym.agents.PPOHyperparams`, expanded for the plant);
        None: nominal training.  Part of the id (``...-seed0-robust`` for every named scenario,
        else the names joined by ``+``); left out of :meth:`to_dict` when None, so the ids of
        nominal trials are those of sweeps made before the field existed.
    :param hyperparams: PPO only: :class:`etc_gym.agents.PPOHyperparams` fields that replace the plant's
        hyperparameter file (``{"n_envs": 4}``; ``plant``, ``update_cost`` and ``total_timesteps``
        are trial fields of their own). :func:`expand_grid` stores every field, resolved, so the
        id changes when the file does and a Ray worker trains exactly what the driver planned.
    """

    kind: str
    plant: str
    model: str = ""
    seed: int | None = None
    rule: str | None = None
    sigma: float | None = None
    update_cost: float | None = None
    timesteps: int | None = None
    eval_states: int = 10
    horizon: float | None = None
    hyperparams: dict[str, Any] = field(default_factory=dict)
    rho: float | None = None
    shield_rho: float | None = None
    scenarios: tuple[str, ...] | None = None
    eval_scenario: str | None = None

    def __post_init__(self) -> None:
        if self.eval_scenario is not None and self.eval_scenario not in NAMED_SCENARIOS:
            raise InvalidInputError(
                f"unknown eval_scenario {self.eval_scenario!r}; named scenarios: {list(NAMED_SCENARIOS)}"
            )
        if self.scenarios is not None:
            object.__setattr__(self, "scenarios", check_training_scenarios(self.scenarios))
            if self.kind != "ppo":
                raise InvalidInputError("an analytic trial takes no training scenarios")
            if self.shield_rho is not None:
                raise InvalidInputError("robust training (scenarios) cannot be combined with the shield (shield_rho)")
        for name in ("rho", "shield_rho"):
            value = getattr(self, name)
            if value is not None:
                real_number(value, name, minimum=0.0, maximum=1.0, high_open=True, alternatives="None")
        certified = self.kind == "analytic" and self.rule in CERTIFIED_RULES
        if certified and (self.rho is None or self.sigma is not None):
            raise InvalidInputError(f"a {self.rule} trial needs a rho and no sigma")
        if self.rho is not None and not certified:
            raise InvalidInputError(f"only the rules {CERTIFIED_RULES} take a rho; {self.rule or 'ppo'} does not")
        if self.shield_rho is not None and self.kind != "ppo":
            raise InvalidInputError("only PPO trials take a shield_rho (train behind the shield)")
        if self.kind not in KINDS:
            raise InvalidInputError(f"trial kind must be one of {KINDS}, got {self.kind!r}")
        if not isinstance(self.plant, str) or not self.plant:
            raise InvalidInputError(f"plant must be a plant name, got {self.plant!r}")
        if self.kind == "analytic":
            if self.rule is None or (self.sigma is None and not certified):
                raise InvalidInputError("an analytic trial needs a rule and a sigma")
            if self.update_cost is not None or self.timesteps is not None or self.seed is not None:
                raise InvalidInputError("an analytic trial takes no seed, update_cost or timesteps")
        else:
            if self.update_cost is None or self.timesteps is None or self.seed is None:
                raise InvalidInputError("a PPO trial needs a seed, an update_cost and timesteps")
            if self.rule is not None or self.sigma is not None:
                raise InvalidInputError("a PPO trial takes no rule or sigma")
            forbidden = {"plant", "update_cost", "total_timesteps", "train_scenarios"} & set(self.hyperparams)
            if forbidden:
                raise InvalidInputError(
                    f"hyperparams must not set {sorted(forbidden)}: they are trial fields of their own"
                )
        if self.kind == "analytic" and self.hyperparams:
            raise InvalidInputError("an analytic trial takes no PPO hyperparams")
        _check_eval_states(self.eval_states)
        _check_horizon(self.horizon)

    # Trials go to worker processes and Ray as plain dicts.
    def to_dict(self) -> dict[str, Any]:
        """The trial as a JSON-ready dict (inverse of :meth:`from_dict`)."""
        data = asdict(self)
        for name in ("rho", "shield_rho", "eval_scenario"):
            if data[name] is None:
                del data[name]  # trials without them keep the ids they had before the fields existed
        if self.scenarios is None:
            del data["scenarios"]  # nominal trials keep the ids they had before the field existed
        else:
            data["scenarios"] = list(self.scenarios)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Trial:
        """A trial from :meth:`to_dict` output; unknown keys are an error."""
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise InvalidInputError(f"unknown trial fields {sorted(unknown)}; allowed: {sorted(names)}")
        return cls(**data)

    @property
    def policy(self) -> str:
        """Label of the trigger: the rule name, ``"ppo"``, ``"ppo+shield"`` or ``"event_ppo+shield"``."""
        if self.kind != "analytic":
            if self.hyperparams.get("decisions") == "event":
                return "event_ppo+shield"
            return "ppo" if self.shield_rho is None else "ppo+shield"
        assert self.rule is not None  # __post_init__: an analytic trial has a rule
        return self.rule

    @property
    def trial_id(self) -> str:
        """Readable, stable id; the hash covers every field, so a changed budget is a new trial."""
        canonical = json.dumps(self.to_dict(), sort_keys=True)
        digest = hashlib.sha1(canonical.encode()).hexdigest()[:8]
        if self.kind == "analytic":
            point = f"{self.rule}-rho{self.rho:.6g}" if self.rho is not None else f"{self.rule}-sigma{self.sigma:.6g}"
        else:
            shield = "" if self.shield_rho is None else f"-shield{self.shield_rho:.6g}"
            point = f"ppo-cost{self.update_cost:.6g}{shield}-seed{self.seed}"
            if self.hyperparams.get("decisions") == "event":
                point = "event-" + point
            if self.scenarios is not None:
                point += (
                    "-robust"
                    if set(self.scenarios) >= set(NAMED_SCENARIOS) - {"mismatched"}
                    else ("-" + "+".join(self.scenarios))
                )
        if self.eval_scenario is not None:
            point += f"-under-{self.eval_scenario}"
        return f"{self.plant}-{point}-{digest}"

    @property
    def group(self) -> str:
        """Key of the merged-table row: every setting but the seed."""
        return json.dumps({k: v for k, v in self.to_dict().items() if k != "seed"}, sort_keys=True)


MAX_EVAL_STATES = 10_000
"""Most random test states of a sweep's evaluations (each is an episode of every trial; the
paper's comparisons use 10)."""
MAX_TRIALS = 100_000
"""Most trials of one sweep (a grid is refused before any trial runs)."""


def _rho(value: Any, name: str) -> float:
    """A certificate's ``rho``: a number in ``[0, 1)``."""
    return real_number(value, name, minimum=0.0, maximum=1.0, high_open=True)


def _non_negative(value: Any) -> bool:
    try:
        real_number(value, "value", minimum=0.0)
    except InvalidInputError:
        return False
    return True


def _check_eval_states(value: Any) -> int:
    try:
        return integer(value, "eval_states", minimum=0, maximum=MAX_EVAL_STATES)
    except InvalidInputError:
        raise InvalidInputError(
            f"eval_states must be a number of random test states from 0 to {MAX_EVAL_STATES}, got {short_repr(value)}"
        ) from None


def _check_horizon(value: Any) -> float | None:
    if value is None:
        return None
    try:
        return positive_number(value, "horizon")
    except InvalidInputError:
        raise InvalidInputError(
            f"horizon must be a positive number of seconds or None, got {short_repr(value)}"
        ) from None


_TRIAL_OWN_HYPERPARAMS = ("plant", "update_cost", "total_timesteps", "notes", "train_scenarios")
"""PPO hyperparameters a trial does not carry: its own fields, and free text."""


def _tidy(value: float) -> float:
    """``value`` to 12 significant digits (0.3 * 0.01 is 0.003, not 0.0030000000000000005)."""
    return float(f"{float(value):.12g}")


def expand_grid(
    plants: Sequence[Plant],
    seeds: Sequence[int] = (0,),
    update_costs: Sequence[float] = (),
    update_cost_factors: Sequence[float] = (),
    rules: Sequence[str] = (),
    sigma_factors: Sequence[float] = (),
    sigmas: Sequence[float] = (),
    timesteps: int | None = None,
    eval_states: int = 10,
    horizon: float | None = None,
    hyperparams: dict[str, Any] | None = None,
    certified_rhos: Sequence[float] = (),
    shield_rhos: Sequence[float | None] = (None,),
    eval_scenario: str | None = None,
    scenarios: Sequence[str] | None = None,
    certified_rules: Sequence[str] = ("greedy_certified",),
    decisions: str = "check",
) -> list[Trial]:
    """The trials of a grid: plants x seeds x update costs (PPO) and plants x rules x sigma.

    :param plants: the plants.
    :param seeds: PPO training seeds.
    :param update_costs: absolute PPO update costs, for every plant.
    :param update_cost_factors: PPO update costs as multiples of each plant's hyperparameter-file
        cost (no costs at all: no PPO trials).
    :param rules: analytic rule names (empty: no analytic trials).
    :param sigma_factors: thresholds as multiples of each plant's reference sigma.
    :param sigmas: absolute thresholds, used for every plant (besides ``sigma_factors``).
    :param timesteps: PPO training budget per trial (the plant's hyperparameter file if None).
    :param eval_states: random test states added to each plant's reference set for evaluation.
    :param horizon: evaluation episode length in seconds (plant default if None).
    :param hyperparams: overrides of PPO hyperparameters for every PPO trial.
    :param certified_rhos: trials of every rule of ``certified_rules`` at these ``rho``.
    :param certified_rules: which of :data:`CERTIFIED_RULES` the ``certified_rhos`` apply to.
    :param decisions: ``"check"`` (PPO deciding at every check instant) or ``"event"`` (the
        event-level trigger, one decision per update, behind the shield: its hyperparameters are
        the plant's ``EVENT_HYPERPARAMS``; ``shield_rhos`` must be numbers).
    :param shield_rhos: every PPO point once per entry: None unshielded, a number: trained behind
        the shield with that ``rho``.
    :param eval_scenario: evaluate every trial under this named scenario (None: nominal).
    :param scenarios: robust training over these named scenarios for every PPO trial (``["robust"]``:
        every named scenario of each plant); None: nominal training.
    :raises ValueError: on an empty grid, a plant without a hyperparameter file (PPO trials), a
        non-positive number, a negative seed, or a hyperparameter override of the wrong type or
        range (checked for every plant before any trial runs).
    """
    if not plants:
        raise InvalidInputError("a sweep needs at least one plant")
    eval_states = _check_eval_states(eval_states)
    horizon = _check_horizon(horizon)
    ppo_points = (len(update_costs) + len(update_cost_factors)) * len(shield_rhos) * len(seeds)
    analytic_points = len(rules) * (len(sigma_factors) + len(sigmas)) + len(certified_rules) * len(certified_rhos)
    if len(plants) * (ppo_points + analytic_points) > MAX_TRIALS:
        raise InvalidInputError(
            f"the grid has {len(plants) * (ppo_points + analytic_points)} points, more than {MAX_TRIALS}; split it "
            "into several sweeps"
        )
    seeds = [integer(seed, f"seeds[{i}]", minimum=0, maximum=2**32 - 1) for i, seed in enumerate(seeds)]
    if len(set(seeds)) != len(seeds):
        raise InvalidInputError(f"seeds must be distinct, got {list(seeds)}")
    for name, values in (
        ("update_costs", update_costs),
        ("update_cost_factors", update_cost_factors),
        ("sigma_factors", sigma_factors),
        ("sigmas", sigmas),
    ):
        bad = [v for v in values if not _non_negative(v)]
        if bad or (name.startswith("sigma") and any(v == 0 for v in values)):
            allowed = "positive" if name.startswith("sigma") else "non-negative"
            raise InvalidInputError(f"{name} must be {allowed} finite numbers, got {short_repr(list(values))}")
    if set(rules) & set(CERTIFIED_RULES):
        raise InvalidInputError(
            f"{sorted(set(rules) & set(CERTIFIED_RULES))} take a rho, not a sigma: give certified_rhos"
        )
    if rules and not (sigma_factors or sigmas):
        raise InvalidInputError("analytic rules need thresholds: give sigma_factors or sigmas")
    certified_rhos = [_rho(r, f"certified_rhos[{i}]") for i, r in enumerate(certified_rhos)]
    shield_rhos = [None if r is None else _rho(r, f"shield_rhos[{i}]") for i, r in enumerate(shield_rhos)]
    if not shield_rhos:
        raise InvalidInputError("shield_rhos must have at least one entry (None: unshielded)")
    unknown = [r for r in certified_rules if r not in CERTIFIED_RULES]
    if unknown:
        raise InvalidInputError(f"unknown certified rules {unknown}; allowed: {list(CERTIFIED_RULES)}")
    if decisions not in ("check", "event"):
        raise InvalidInputError(f"decisions must be 'check' or 'event', got {decisions!r}")
    if decisions == "event" and any(r is None for r in shield_rhos):
        raise InvalidInputError("event-level PPO trains behind the shield: give numbers in shield_rhos, not None")
    ppo = bool(update_costs or update_cost_factors)
    if ppo and not seeds:
        raise InvalidInputError("PPO trials need at least one seed")
    if ppo and timesteps is not None:
        positive_integer(timesteps, "timesteps", alternatives="None")
    trials: list[Trial] = []
    for plant in plants:
        if not isinstance(plant, Plant):
            raise InvalidTypeError(f"plants must be etc_gym Plant objects, got {type(plant).__name__}")
        reference_sigma = plant.reference_sigma
        plant_sigmas = sorted({_tidy(f * reference_sigma) for f in sigma_factors} | {_tidy(s) for s in sigmas})
        if eval_scenario is not None:
            named_scenario(eval_scenario, plant)  # unknown, or mismatched without parameters -> ValueError
        EnvConfig(horizon=horizon).resolved(plant)  # at most MAX_STEPS check periods per episode
        common: _CommonFields = {
            "model": plant.fingerprint,
            "eval_states": eval_states,
            "horizon": horizon,
            "eval_scenario": eval_scenario,
        }
        for rule in rules:
            for sigma in plant_sigmas:
                trials.append(Trial("analytic", plant.name, rule=rule, sigma=sigma, **common))
        for rule in certified_rules:
            for rho in sorted({_tidy(r) for r in certified_rhos}):
                trials.append(Trial("analytic", plant.name, rule=rule, rho=rho, **common))
        if not ppo:
            continue
        # the plant's own file: the default budget, the scale of its update cost, every setting
        file = hyperparams_for(plant, decisions).with_overrides(
            **(hyperparams or {})
        )  # unknown names, bad values -> ValueError
        check_run_size(file, plant)  # a network or a rollout buffer too large fails here, not in every trial
        budget = int(timesteps if timesteps is not None else file.total_timesteps)
        file.with_overrides(total_timesteps=budget)  # the budget's own range (at most MAX_TIMESTEPS)
        resolved = {k: v for k, v in file.to_dict().items() if k not in _TRIAL_OWN_HYPERPARAMS}
        if resolved.get("train_scenario_scale") == 1.0:
            del resolved["train_scenario_scale"]  # the default: the ids of nominal trials stay as they were
        plant_scenarios = check_training_scenarios(scenarios, plant)  # unknown names -> ValueError
        costs = sorted({_tidy(f * file.update_cost) for f in update_cost_factors} | {_tidy(c) for c in update_costs})
        for cost in costs:
            for shield_rho in shield_rhos:
                for seed in seeds:
                    trials.append(
                        Trial(
                            "ppo",
                            plant.name,
                            seed=int(seed),
                            update_cost=cost,
                            timesteps=budget,
                            hyperparams=resolved,
                            shield_rho=None if shield_rho is None else _tidy(shield_rho),
                            scenarios=plant_scenarios,
                            **common,
                        )
                    )
    if not trials:
        raise InvalidInputError(
            "the grid is empty: give update costs (PPO), rules with sigmas or certified rhos (analytic)"
        )
    ids = [t.trial_id for t in trials]
    if len(set(ids)) != len(ids):
        raise InvalidInputError("the grid has duplicate trials (repeated rules, costs or sigmas)")
    return trials
