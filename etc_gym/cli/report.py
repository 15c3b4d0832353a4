"""The comparison a training run or ``etc-gym evaluate`` prints and writes: the trigger beside every
analytic rule (:func:`compare_and_report`), then the certified comparison (:func:`certified_report`)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the commands import their libraries when they run: --help and --version answer at once
    import numpy as np

    from etc_gym.plants import Plant
    from etc_gym.protocols import Trigger

__all__ = ["certified_report", "compare_and_report"]


def compare_and_report(
    trigger: Trigger,
    plant: Plant,
    out_dir: Path,
    n_test_states: int,
    sweep: bool,
    progress: bool,
    certified: bool = True,
    event_trigger: Trigger | None = None,
    event_label: str = "event-level ppo + shield",
) -> None:
    """Evaluate the trigger and every analytic rule on the test states; print and write the results
    (with ``event_trigger``, an event-level trigger, in the certified comparison too, as ``event_label``)."""
    from etc_gym import baselines
    from etc_gym.agents.training import comparison_initial_states
    from etc_gym.evaluation import evaluate
    from etc_gym.experiments.compare import PAPER_RULE, analytic_baselines, compare, pareto_series
    from etc_gym.experiments.plots import plot_pareto, plot_trajectories

    states = comparison_initial_states(plant, n_test_states)
    # Time-triggered control at the learned trigger's average rate needs that rate first.
    learned = evaluate(trigger, states, plant=plant, reference=False, record_trajectory=True)
    ppo_rate = learned.aggregate["updates_per_second"]
    policies = {"ppo": trigger, **analytic_baselines(plant, ppo_updates_per_second=ppo_rate)}
    comparison = compare(
        policies, plant, states, record=("ppo", PAPER_RULE), progress=progress, known_results={"ppo": learned}
    )
    print(comparison.table())
    paths = comparison.write(out_dir)

    series = []
    if sweep:
        reference_costs = comparison.reference_costs
        if reference_costs is None:
            raise RuntimeError("the comparison has no reference costs for the Pareto lines")
        sigma = plant.reference_sigma
        sigmas: dict[str, Trigger] = {
            f"{f:g}x": baselines.make_rule(PAPER_RULE, plant, sigma=f * sigma) for f in (0.25, 1, 4, 16)
        }
        series.append(pareto_series(f"{PAPER_RULE} over sigma", sigmas, plant, states, reference_costs))
        mean_iet = comparison.row(PAPER_RULE).inter_event_mean_ms / 1e3
        periods: dict[str, Trigger] = {
            f"{f:g}x": baselines.make_rule("time_triggered", plant, period=f * mean_iet) for f in (1, 4, 16)
        }
        series.append(pareto_series("time-triggered over period", periods, plant, states, reference_costs))
    points = {r.name: (r.updates_mean, r.cost_ratio_mean) for r in comparison.rows if r.name not in ("never",)}
    failed = [r.name for r in comparison.rows if r.failures]
    plot_pareto(out_dir / "pareto.png", plant.name, points, series, failed)
    plot_trajectories(out_dir / "trajectories.png", plant, comparison.results, ("ppo", PAPER_RULE))
    print(f"wrote {paths['json']}, {paths['csv']}, {out_dir / 'pareto.png'}, {out_dir / 'trajectories.png'}")
    if certified:
        certified_report(
            trigger, plant, out_dir, states, progress, event_trigger=event_trigger, event_label=event_label
        )


def certified_report(
    trigger: Trigger | None,
    plant: Plant,
    out_dir: Path,
    states: np.ndarray,
    progress: bool,
    event_trigger: Trigger | None = None,
    event_label: str = "event-level ppo + shield",
) -> None:
    """The certified comparison (rho = 0): the learned trigger bare and behind the shield (an
    event-level one behind its shield), beside the analytic certified frontier (the limit, the
    robust planner, and the open-loop schedule at :data:`~etc_gym.experiments.certified.MAIN_JOB_BUDGET`),
    every row with its robustness column; printed, written as JSON and drawn (updates against D)."""
    from etc_gym.agents import LearnedTrigger
    from etc_gym.agents.events import EventLevelTrigger
    from etc_gym.agents.shielded import ShieldedTrigger, shielded
    from etc_gym.experiments.certified import MAIN_JOB_BUDGET, analytic_frontier, certified_comparison

    triggers: dict[str, Trigger] = {}
    focus = None
    if isinstance(trigger, EventLevelTrigger):
        event_trigger, trigger = trigger, None
    if trigger is not None:
        learned = trigger.trigger if isinstance(trigger, ShieldedTrigger) else trigger  # the network's own decisions
        triggers["ppo (no shield)"] = learned
        if isinstance(learned, LearnedTrigger):
            triggers["ppo + shield (rho=0)"] = shielded(learned, rho=0.0)
            focus = "ppo + shield (rho=0)"
    if event_trigger is not None:
        triggers[event_label] = event_trigger
        focus = event_label
    triggers.update(analytic_frontier(plant, states, rho=0.0, schedule_budget=MAIN_JOB_BUDGET, progress=progress))
    comparison = certified_comparison(triggers, plant, states, rho=0.0, progress=progress)
    print()
    print(comparison.table(focus=focus))
    path = comparison.write(out_dir)
    comparison.plot(out_dir / "certified.png")
    print(f"wrote {path}, {out_dir / 'certified.png'}")
