"""Experiments (layer 7): the paper's reproduction, sweeps, the learned-vs-analytic comparison, plots.

* :mod:`~etc_gym.experiments.reproduce`: every experiment of the paper, the paper's value beside ours;
* :mod:`~etc_gym.experiments.sweep`: grids over plants, seeds, update costs and thresholds;
* :mod:`~etc_gym.experiments.compare`: a learned trigger beside the analytic rules;
* :mod:`~etc_gym.experiments.plots`: Pareto, trajectory and learning-curve figures.
"""
