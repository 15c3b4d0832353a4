"""Command-line options shared by ``train.py`` / ``etc-gym train`` and ``etc-gym sweep``."""

from __future__ import annotations

import argparse

from etc_gym.envs.scenario import NAMED_SCENARIOS

__all__ = ["add_scenario_options"]


def add_scenario_options(parser: argparse.ArgumentParser | argparse._ArgumentGroup, *, what: str, of: str) -> None:
    """``--scenarios NAME ...`` and ``--robust`` (``= --scenarios robust``), mutually exclusive:
    the named scenarios (:data:`~etc_gym.envs.scenario.NAMED_SCENARIOS`) of robust training.

    :param what: the training the options are for, e.g. ``"robust training"``.
    :param of: whose named scenarios ``--robust`` takes, e.g. ``"the plant"``.
    """
    robust = parser.add_mutually_exclusive_group()
    robust.add_argument(
        "--scenarios",
        nargs="+",
        default=None,
        metavar="NAME",
        help=f"{what}: every training episode draws one of these named scenarios ({', '.join(NAMED_SCENARIOS)}) "
        "and a magnitude uniform in [0, the named one]",
    )
    robust.add_argument(
        "--robust",
        dest="scenarios",
        action="store_const",
        const=["robust"],
        help=f"{what} over every named scenario of {of} (= --scenarios robust)",
    )
