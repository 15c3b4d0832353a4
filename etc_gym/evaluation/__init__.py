"""Evaluation of triggering policies (layer 5, above :mod:`etc_gym.baselines`).

* :mod:`~etc_gym.evaluation.runner`: :func:`evaluate`, any policy at check instants, in lockstep
  through the environments' step;
* :mod:`~etc_gym.evaluation.continuous`: :func:`evaluate_exact`, analytic rules with continuous
  monitoring (exact event times);
* :mod:`~etc_gym.evaluation.metrics`: episode records and the metrics computed from them;
* :mod:`~etc_gym.evaluation.results`: :class:`EvaluationResult` (table, JSON, CSV);
* :mod:`~etc_gym.evaluation.certificate`: :func:`evaluate_certified` (avoidable / unavoidable
  breaches of the certificate on exact states), :func:`longest_certified_period`;
* :mod:`~etc_gym.evaluation.robustness`: :func:`check_robustness` (the same trigger from perturbed
  starts and with a finer integrator);
* :mod:`~etc_gym.evaluation.schedule`: :func:`search_certified_schedules`, the open-loop
  certified schedule with the fewest updates found from each start (a beam search on the exact
  model or on an ensemble, replayed in the environment and validated on fresh perturbations);
* :mod:`~etc_gym.evaluation.statistics`: :func:`mean_ci` (seeded bootstrap), :func:`separated`,
  :func:`beats`.
"""

from etc_gym.evaluation.certificate import CertifiedPeriod, evaluate_certified, longest_certified_period
from etc_gym.evaluation.continuous import evaluate_exact, monitoring_kind, simulate_exact
from etc_gym.evaluation.metrics import (
    ZENO_MIN_RUN,
    EpisodeMetrics,
    EpisodeRecord,
    aggregate_metrics,
    episode_metrics,
    inter_event_stats,
)
from etc_gym.evaluation.results import EvaluationResult
from etc_gym.evaluation.robustness import Perturbation, RobustnessCheck, check_robustness, perturbed_starts
from etc_gym.evaluation.runner import evaluate, policy_description, policy_plant, resolve_initial_states
from etc_gym.evaluation.schedule import (
    CertifiedSchedule,
    CertifiedSchedules,
    ScheduleWarning,
    search_certified_schedule,
    search_certified_schedules,
)
from etc_gym.evaluation.statistics import (
    Interval,
    beats,
    beats_paired,
    mean_ci,
    paired_difference_ci,
    separated,
)

__all__ = [
    "CertifiedSchedule",
    "CertifiedSchedules",
    "ScheduleWarning",
    "search_certified_schedule",
    "search_certified_schedules",
    "ZENO_MIN_RUN",
    "CertifiedPeriod",
    "Interval",
    "beats",
    "beats_paired",
    "paired_difference_ci",
    "evaluate_certified",
    "longest_certified_period",
    "mean_ci",
    "separated",
    "EpisodeMetrics",
    "EpisodeRecord",
    "EvaluationResult",
    "aggregate_metrics",
    "episode_metrics",
    "evaluate",
    "evaluate_exact",
    "inter_event_stats",
    "monitoring_kind",
    "policy_description",
    "policy_plant",
    "resolve_initial_states",
    "simulate_exact",
    "Perturbation",
    "RobustnessCheck",
    "check_robustness",
    "perturbed_starts",
]
