"""The episode history the environments keep for rendering: a ring buffer of the last seconds.

Numpy only: an environment with a render mode keeps one from its ``__init__``;
:class:`etc_gym.envs.rendering.Renderer` draws frames from it.
"""

from __future__ import annotations

import numpy as np

from etc_gym.errors import InvalidInputError

__all__ = ["EpisodeHistory", "MAX_HISTORY_STEPS"]

MAX_HISTORY_STEPS = 1_000_000
"""The most check instants a history (a frame's window) keeps: a million samples, some 50 MB for
the MIP's six states; a longer ``render_window`` is refused (a frame could not show them apart)."""


class EpisodeHistory:
    """Ring buffer of the last ``window`` seconds (or ``window_steps`` check instants) of an episode.

    Each sample is ``(time, x (n,), |e_v|, threshold, updated)``.  :meth:`append` only writes into
    preallocated arrays (about 1 us per call); nothing is allocated until a frame is drawn.

    :param n_states: plant dimension ``n``.
    :param dt: check period in seconds (sets the capacity from ``window``).
    :param window: seconds kept (default 2 s); ignored if ``window_steps`` is given.
    :param window_steps: number of check instants kept.
    """

    __slots__ = ("n", "dt", "capacity", "_t", "_x", "_ev", "_thr", "_upd", "_i", "_count")

    def __init__(self, n_states: int, dt: float, window: float = 2.0, window_steps: int | None = None) -> None:
        if n_states < 1:
            raise InvalidInputError(f"n_states must be >= 1, got {n_states}")
        if not dt > 0:
            raise InvalidInputError(f"dt must be > 0, got {dt}")
        if window_steps is None:
            if not (window > 0 and np.isfinite(window)):
                raise InvalidInputError(f"render window must be a positive finite number of seconds, got {window}")
            if window / dt > MAX_HISTORY_STEPS:
                raise InvalidInputError(
                    f"render window {window:g} s is {window / dt:.3g} check periods of {dt:g} s; a frame keeps at most "
                    f"{MAX_HISTORY_STEPS:,} (a window of at most {MAX_HISTORY_STEPS * dt:g} s)"
                )
            window_steps = int(round(window / dt)) + 1
        if not 2 <= window_steps <= MAX_HISTORY_STEPS + 1:
            raise InvalidInputError(
                f"the history must hold from 2 to {MAX_HISTORY_STEPS + 1:,} samples, got {window_steps}"
            )
        self.n = int(n_states)
        self.dt = float(dt)
        self.capacity = int(window_steps)
        self._t = np.zeros(self.capacity)
        self._x = np.zeros((self.capacity, self.n))
        self._ev = np.zeros(self.capacity)
        self._thr = np.zeros(self.capacity)
        self._upd = np.zeros(self.capacity, dtype=bool)
        self._i = 0
        self._count = 0

    @property
    def window(self) -> float:
        """Time span covered by a full buffer, seconds."""
        return (self.capacity - 1) * self.dt

    def __len__(self) -> int:
        return self._count

    def clear(self) -> None:
        """Forget every sample (call on reset)."""
        self._i = 0
        self._count = 0

    def append(self, time: float, state, error_v: float, threshold: float, updated: bool) -> None:
        """Record one check instant (``state`` is copied)."""
        i = self._i
        self._t[i] = time
        self._x[i] = state
        self._ev[i] = error_v
        self._thr[i] = threshold
        self._upd[i] = updated
        i += 1
        self._i = 0 if i == self.capacity else i
        if self._count < self.capacity:
            self._count += 1

    def extend(self, times, states, errors_v, thresholds, updated) -> None:
        """Record many check instants at once, in time order, as :meth:`append` one by one would
        (the oldest dropped first once the buffer is full; arrays of one length, ``states``
        ``(m, n)``)."""
        times = np.asarray(times, dtype=float)
        m = times.shape[0]
        if m == 0:
            return
        columns = (times, np.asarray(states, dtype=float), errors_v, thresholds, updated)
        keep = min(m, self.capacity)
        at = (self._i + np.arange(m - keep, m)) % self.capacity
        for buffer, values in zip((self._t, self._x, self._ev, self._thr, self._upd), columns):
            buffer[at] = np.asarray(values)[m - keep :]
        self._i = int((self._i + m) % self.capacity)
        self._count = min(self.capacity, self._count + m)

    def _ordered(self, a: np.ndarray) -> np.ndarray:
        if self._count < self.capacity:
            return a[: self._count]
        return np.concatenate((a[self._i :], a[: self._i]))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(t, x, e_v, threshold, updated)`` in time order (copies for a full buffer, views otherwise)."""
        return (
            self._ordered(self._t),
            self._ordered(self._x),
            self._ordered(self._ev),
            self._ordered(self._thr),
            self._ordered(self._upd),
        )

    def latest(self) -> tuple[float, np.ndarray] | None:
        """``(time, state)`` of the newest sample, or None if empty."""
        if self._count == 0:
            return None
        j = self._i - 1
        return float(self._t[j]), self._x[j].copy()
