"""The scenario's random numbers: per-episode streams, read ahead in blocks
(:class:`ScenarioDraws`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ScenarioStreams:
    """The random streams of one episode under a scenario, split so that the disturbance
    realisation does not depend on the actions (the same for every policy from the same seed)."""

    disturbance: np.random.Generator
    noise: np.random.Generator
    loss: np.random.Generator

    @classmethod
    def from_generator(cls, rng: np.random.Generator) -> ScenarioStreams:
        """Three independent streams seeded from one draw of the episode's generator."""
        seeds = np.random.SeedSequence(int(rng.integers(2**63))).spawn(3)
        return cls(*(np.random.default_rng(s) for s in seeds))


DRAW_BLOCK_STEPS = 32
"""Fewest check periods of random draws an episode's streams buffer at a time (:class:`BufferedDraws`)."""

DRAW_BUFFER_VALUES = 1 << 18
"""Values a batch buffers per kind of draw, beyond ``DRAW_BLOCK_STEPS`` periods' (2 MB): small
batches buffer more periods, so that refills (one generator call per episode) are rare."""


class BufferedDraws:
    """The next draws of one generator per episode, buffered so that a step takes them vectorised.

    Row ``i`` holds, in order, the next values generator ``i`` gives (``random()`` doubles, or
    ``standard_normal()`` values): numpy's ``Generator`` draws element by element, so a block of
    ``k`` values is exactly the next ``k`` single draws, and consuming the buffer in order gives
    every episode the numbers (and the order) of drawing from its own generator one call at a
    time.  A row is refilled (one generator call) when fewer than a step's draws are left.

    :param generators: one per episode; used by this buffer only.
    :param normal: standard normal values, else uniform doubles in ``[0, 1)``.
    :param width: values buffered per row.
    """

    def __init__(self, generators: list[np.random.Generator], normal: bool, width: int) -> None:
        self.generators = list(generators)
        self.normal = normal
        self.width = int(width)
        self.values = np.empty((len(self.generators), self.width))
        self.position = np.full(len(self.generators), self.width, dtype=np.int64)  # empty until used

    def ensure(self, count: int) -> None:
        """Every row holds at least ``count`` unused values (refilling the rows that do not)."""
        values, width = self.values, self.width
        for i in np.flatnonzero(self.position > width - count).tolist():
            used = int(self.position[i])
            left = width - used
            if left:
                values[i, :left] = values[i, used:].copy()
            if self.normal:
                self.generators[i].standard_normal(out=values[i, left:])
            else:
                self.generators[i].random(out=values[i, left:])
            self.position[i] = 0

    def peek(self, count: int, offset: np.ndarray | None = None) -> np.ndarray:
        """The next ``count`` unused values of every row (after skipping ``offset`` of them), ``(B, count)``."""
        start = self.position if offset is None else self.position + offset
        rows = start.shape[0]
        first = int(start[0]) if rows else 0
        if not np.count_nonzero(start != first):  # every row at the same place (the common case): a slice
            return self.values[:, first : first + count].copy()
        # values[i, start[i] + j], taken from the flat buffer (cheaper than take_along_axis)
        index = start + np.arange(0, rows * self.width, self.width)
        if count == 1:
            return self.values.reshape(-1).take(index)[:, None]
        return self.values.reshape(-1).take(index[:, None] + np.arange(count))

    def take(self, count: int, where: np.ndarray | None = None) -> np.ndarray:
        """Consume the next ``count`` values of every row (of the rows ``where``; all rows are returned)."""
        self.ensure(count)
        out = self.peek(count)
        self.position += count if where is None else count * where
        return out

    def select(self, keep: np.ndarray) -> None:
        self.generators = [g for g, k in zip(self.generators, keep) if k]
        self.values, self.position = self.values[keep], self.position[keep]

    def replace(self, index: np.ndarray, fresh: BufferedDraws) -> None:
        """Rows ``index`` become the rows of ``fresh`` (new episodes)."""
        for i, gen in zip(index.tolist(), fresh.generators):
            self.generators[i] = gen
        self.values[index], self.position[index] = fresh.values, fresh.position


class ScenarioDraws:
    """The random streams (:class:`ScenarioStreams`) of a batch of episodes, buffered per kind."""

    def __init__(
        self, streams: list[ScenarioStreams], n: int, m: int, band_limited: bool, rows: int | None = None
    ) -> None:
        rows = max(1, len(streams) if rows is None else rows)  # the batch's size: it sets the widths

        def width(per_step: int) -> int:  # the values per row: at least DRAW_BLOCK_STEPS periods
            return per_step * max(DRAW_BLOCK_STEPS, min(4096, DRAW_BUFFER_VALUES // (rows * per_step)))

        self.noise = BufferedDraws([s.noise for s in streams], True, width(n))
        per_step = m if band_limited else 1 + m
        self.disturbance = BufferedDraws([s.disturbance for s in streams], band_limited, width(per_step))
        self.loss = BufferedDraws([s.loss for s in streams], False, width(1))

    def __len__(self) -> int:
        return len(self.loss.generators)

    def select(self, keep: np.ndarray) -> None:
        for draws in (self.noise, self.disturbance, self.loss):
            draws.select(keep)

    def replace(self, index: np.ndarray, fresh: ScenarioDraws) -> None:
        for mine, theirs in zip(
            (self.noise, self.disturbance, self.loss), (fresh.noise, fresh.disturbance, fresh.loss)
        ):
            mine.replace(index, theirs)
