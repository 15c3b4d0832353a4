"""The frames of an event-level episode (``## Rendering`` of
:class:`~etc_gym.envs.event_env.EventLevelVectorEnv`): one frame per decision, drawn from the holds
recorded so far.

Only the holds (their start and length) are recorded (:class:`EventFrames`); their check instants
are recomputed when a frame is drawn, with the model's rollout of the step
(:meth:`~etc_gym.envs.rollouts.CertifiedModel.states_at`), so a render mode costs nothing until a
frame is asked for.
"""

from __future__ import annotations

import itertools
from typing import TYPE_CHECKING, Any

import numpy as np

from etc_gym.checks import positive_number
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.history import MAX_HISTORY_STEPS, EpisodeHistory
from etc_gym.envs.rollouts import CertifiedModel
from etc_gym.errors import InvalidInputError
from etc_gym.plants.numeric import Plant

if TYPE_CHECKING:
    from etc_gym.envs.rendering import Renderer

__all__ = ["RENDER_FPS", "EventFrames", "frame_window"]

RENDER_FPS = 4
"""Frames per second of an event-level video or window: one frame per decision, so an episode of
20 decisions plays for 5 s."""


def frame_window(seconds: float) -> float:
    """The first of 2, 5, 10, 20, 50, ... seconds that is at least ``seconds``: the default
    ``render_window`` of a frame, so that a scale changes only when a longer hold comes."""
    window = 2.0
    factors = itertools.cycle((2.5, 2.0, 2.0))  # 2 -> 5 -> 10 -> 20 -> 50 ...
    while window < seconds:
        window *= next(factors)
    return window


class EventFrames:
    """Sub-env 0's holds of an event-level episode and the frames drawn from them.

    :param plant: the plant (its drawing, its diagnostics for ``|e_v|`` and the threshold).
    :param config: the env's settings (``sigma`` of the threshold).
    :param model: the nominal model whose rollout gives a hold's states.
    :param dt: the check period [s].
    :param render_window: seconds of history in a frame (None: fitted to the holds, :func:`frame_window`).
    :raises ValueError: a ``render_window`` that is not a positive number or past
        :data:`~etc_gym.envs.history.MAX_HISTORY_STEPS` check periods.
    """

    def __init__(
        self, plant: Plant, config: EnvConfig, model: CertifiedModel, dt: float, render_window: float | None
    ) -> None:
        self.plant, self.config, self.model, self.dt = plant, config, model, dt
        self.window = None if render_window is None else positive_number(render_window, "render_window [s]")
        """Seconds of history in a frame (None: fitted to the holds)."""
        if self.window is not None and self.window / dt > MAX_HISTORY_STEPS:
            raise InvalidInputError(
                f"render_window must be at most {MAX_HISTORY_STEPS * dt:g} s ({MAX_HISTORY_STEPS:,} check "
                f"periods of {dt:g} s), got {render_window!r}"
            )
        self.holds: list[tuple[float, np.ndarray, int]] = []
        """The holds of this episode: (time, state at the update, periods held)."""
        self.renderer: Renderer | None = None

    def record(self, time: float, state: np.ndarray, held: int) -> None:
        """One hold: updated at ``time`` in ``state``, held ``held`` check periods."""
        self.holds.append((time, state, held))

    def clear(self) -> None:
        """Forget the holds (a new episode)."""
        self.holds.clear()

    def history(self, time: np.ndarray, state: np.ndarray, held_state: np.ndarray) -> EpisodeHistory:
        """The last window at every check instant, as a frame draws it: each recorded hold's states
        (the update's check instant flagged, as an update tick), from the model's rollout of the step
        with the update's input held, then the current state (``time`` an array of one instant)."""
        dt = self.dt
        window = self.window
        if window is None:  # the whole of the episode's longest hold so far, with a tenth to spare
            window = frame_window(1.1 * dt * max((held for _, _, held in self.holds), default=1))
            window = min(window, MAX_HISTORY_STEPS * dt)  # a frame's most (far past any practical hold)
        history = EpisodeHistory(self.plant.n, dt, window=window)
        start = float(time[0]) - history.window - dt
        for t, x, held in self.holds:
            if t + held * dt < start:
                continue  # the hold ended before the window
            states = self.model.states_at(x[None, :], self.model.control(x[None, :]), np.zeros(1), [np.arange(held)])[0]
            updated = np.zeros(held, dtype=bool)
            updated[0] = True
            history.extend(t + dt * np.arange(held), states, *self._norms(states, x), updated)
        now = state[None, :]
        history.extend(time, now, *self._norms(now, held_state), np.zeros(1, dtype=bool))
        return history

    def _norms(self, states: np.ndarray, held: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``|e_v|`` and the paper's threshold at ``states`` (``(k, n)``) with the input of ``held`` held."""
        columns = [states[:, i] for i in range(self.plant.n)]
        held_columns = [np.full(states.shape[0], held[i]) for i in range(self.plant.n)]
        with np.errstate(all="ignore"):
            diagnostics = self.plant.kernels.diagnostics(*columns, *held_columns)
        return np.asarray(diagnostics[2], dtype=float), self.config.sigma * np.asarray(diagnostics[3], dtype=float)

    def draw(self, mode: str, history: EpisodeHistory, title: str | None, fps: int) -> list[np.ndarray] | None:
        """A list of one ``(H, W, 3)`` uint8 frame of ``history`` (``rgb_array``), or draw it in a
        window (``human``; None)."""
        from etc_gym.envs.rendering import Renderer

        if self.renderer is None:
            self.renderer = Renderer.for_plant(self.plant, self.dt, title, fps)
        if mode == "rgb_array":
            return [self.renderer.render_rgb(history)]
        self.renderer.render_human(history)
        return None

    def close(self) -> None:
        """Close the render window, if any."""
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["renderer"] = None  # a matplotlib figure: made again on the next frame
        return state
