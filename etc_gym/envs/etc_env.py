"""The update-or-hold environment, one class for every plant."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from etc_gym.errors import InvalidInputError

if TYPE_CHECKING:
    from etc_gym.envs.rendering import Renderer

from etc_gym.envs.batch import BatchState
from etc_gym.envs.config import EnvConfig
from etc_gym.envs.core import EventTriggeredCore
from etc_gym.envs.display import declared_render_modes
from etc_gym.envs.history import EpisodeHistory
from etc_gym.plants.numeric import Plant
from etc_gym.plants.registry import resolve_plant

__all__ = ["EventTriggeredEnv"]


class EventTriggeredEnv(gym.Env):
    """Decide, at every check instant, whether a fixed stabilizing controller's output is updated.

    ## Description

    The plants are the nonlinear systems with center manifolds of Saradagi et al.,
    "Event-triggered Control for Nonlinear Systems with Center Manifolds": ``"example1"``
    (eq. ``example_1_origin``, exact manifold ``v = y^2``), ``"example2"`` (eq. ``sys_ex2``,
    approximate manifolds) and ``"mip"`` (the Mobile Inverted Pendulum robot, eq.
    ``lin_model1`` with controller ``part_control``).  The controller is never learned: the agent
    decides only *when* its output ``u = K(x)`` is recomputed from the current state.  Between
    updates the input is held (zero-order hold) and the plant is integrated with a fixed-step RK4
    method (``substeps`` steps per check period ``dt``).

    ## Action Space

    ``Discrete(2)``: ``0`` holds the last control value, ``1`` recomputes it from the current
    state ``x(t_k)`` and then holds the new value over ``[t_k, t_k + dt]`` (``False`` and
    ``True``, numpy's too, are 0 and 1, as ``Discrete(2).contains`` takes them).  ``reset`` computes
    the first control value from the initial state: ``t_0`` is always an event.

    ## Observation Space

    A float32 ``Box`` of ``2 n + 4`` entries (``n`` states):

    | index | observation | min | max |
    |---|---|---|---|
    | 0 .. n-1 | state ``x(t)`` | ``-observation_bound`` | ``observation_bound`` |
    | n .. 2n-1 | error ``e = x(t_i) - x(t)`` since the last update ``t_i`` | ``-2 bound`` | ``2 bound`` |
    | 2n | time since the last update [s] | 0 | ``horizon + dt`` |
    | 2n+1 | ``log10(|e_v| + 1e-12)`` | -12 | 6 |
    | 2n+2 | ``log10(|w| + |y|^(p+1) + 1e-12)`` | -12 | 6 |
    | 2n+3 | ``log10(|(y; w)| + 1e-12)`` | -12 | 6 |

    ``(y; v) = M^{-1} x`` are the paper's coordinates and ``w = v - h(y)`` (exact ``h`` where
    known, else ``h^a`` of order ``manifold_order``).  The physical entries are stored as they
    are, so ``env.unwrapped.codec.decode(obs)`` recovers the state and the error, and the analytic
    rules of ``etc_gym.baselines`` act on observations alone.

    ## Rewards

    ``r = -update_cost * [update] - state_cost * int_{t_k}^{t_k+dt} |x|^2 dt - failure_penalty * [failure]
    - error_cost * |x(t_i) - x(t_k+dt)|^2 dt`` (``t_i`` the last update: the holding error the
    held input carries into the next period; ``error_cost`` is 0 by default).
    Each term is reported in ``info["reward_terms"]`` under ``"update"``, ``"state"``, ``"failure"``,
    ``"error"``.

    ## Starting State

    By default drawn from the plant's documented distribution (``self.np_random``): Example 1, a
    point at a uniform angle and radius uniform in [0.05, 0.15] (the paper's circle has radius
    0.1); Example 2, a random direction scaled by (0.4, 0.1, 0.1) times U(0.1, 1) times sqrt(3);
    MIP, upright at rest at a position uniform in the disc of radius 3 m with a uniform heading.
    ``reset(options={"initial_state": x0})`` starts at ``x0``; ``reset(options={"initial_set":
    "paper", "index": i})`` at row ``i`` of an initial set of the plant (``"reference"`` for every
    plant, ``"paper"`` and the others of the paper's plants; ``index`` random if omitted).

    ## Episode End

    * Termination: the state leaves the plant's domain (Example 1: the paper's ``S_1``,
      ``|y| <= 1/sqrt(6)``, ``|w| <= 1/6``; Example 2: ``|x|_inf < 1``; MIP: ``x1, x2`` in
      (-1, 1), ``|pitch| < pi/2``, rates bounded) or becomes non-finite.
    * Truncation: at the horizon (in seconds; Example 1: 25 s, Example 2: 20 s, MIP: 50 s).
    * After either, ``step`` raises ``RuntimeError`` until ``reset`` (Gymnasium's classic envs
      warn and keep stepping; past the end the state may have left the domain, and the
      observation its space).

    ## Info

    Every step: ``updated``, ``time``, ``inter_event_time`` (present only when an update at this
    check instant ends an inter-event interval: its length in seconds), ``error_norm`` ``|e|``, ``error_v_norm`` ``|e_v|``, ``threshold``
    ``sigma (|w| + |y|^(p+1))``, ``lyapunov_before`` and ``lyapunov_after`` (``V = |y| +
    sqrt(w' P w)``, eq. ``lyap_prop2``), ``stability_violation`` (``V`` grew by more than
    ``violation_tolerance`` relative plus 1e-12), ``failed``, ``non_finite``, ``state_cost`` and
    ``reward_terms``.

    ## Arguments

    ``gymnasium.make("etc_gym:etc_gym/CenterManifoldExample1-v0", dt=0.003, horizon=25.0,
    substeps=1, update_cost=0.01, state_cost=1.0, failure_penalty=10.0, error_cost=0.0, manifold_order=None,
    sigma=None, violation_tolerance=1e-6)``; every setting of
    :class:`~etc_gym.envs.config.EnvConfig` is accepted, and ``manifold_order`` chooses the
    plant's default order of ``h^a``.  ``plant`` is a plant name or a
    :class:`~etc_gym.plants.numeric.Plant` object (``EventTriggeredEnv(plant, ...)``).  Default
    check periods (the plant's task defaults): Example 1, 3 ms (the paper's rule has inter-event
    times of 30 ms and more); Example 2, 2 ms; MIP, 2 ms.

    ## Training ids

    Each plant also has a ``-Train-v0`` id (``etc_gym/CenterManifoldExample1-Train-v0``,
    ``etc_gym/CenterManifoldExample2-Train-v0``, ``etc_gym/MobileInvertedPendulum-Train-v0``)
    with the settings etc-gym's PPO trains on (``etc_gym.agents.hyperparams``: ``update_cost``
    and ``train_env``; Example 1: 15 ms / 10 s, Example 2: 20 ms / 10 s, MIP: 20 ms / 20 s,
    with their ``state_cost`` and ``failure_penalty``) and ``max_episode_steps`` set to the
    horizon's 667, 500 and 1000 check periods, so episodes end under default RL tooling.  Train
    on them; evaluate on the paper-horizon ids above, which are unchanged (no
    ``max_episode_steps``; 8334, 10000 and 25000 steps).  Use the ``"etc_gym:"`` form of an id
    (``gymnasium.make("etc_gym:etc_gym/CenterManifoldExample1-Train-v0")``) in worker processes:
    it imports etc-gym, the plain id needs ``import etc_gym`` in that process.

    ## Rendering

    ``render_mode="rgb_array"`` (``render()`` returns a ``(H, W, 3)`` uint8 frame of a fixed shape
    per plant: 500 x 800 for Example 1, Example 2 and user plants, 620 x 1000 for the MIP) or
    ``"human"`` (the same frame in a matplotlib window, drawn at every ``reset`` and ``step``;
    without a display it warns once and shows nothing).  A frame shows the last ``render_window``
    seconds (default 2 s): the state trajectories, ``|e_v|`` against the paper's threshold
    ``sigma (|w| + |y|^(p+1))`` on a log scale, the update instants as ticks and, for the MIP, a
    side view of the robot (wheel and pendulum at the current position and pitch) and a top view
    of its position trail.  The history is recorded only when a render mode is set, so unrendered
    stepping costs nothing extra.  An unknown mode raises the ``AssertionError`` of Gymnasium's
    environment checker (``"... unsupported render mode. Render mode: ..., modes: [...]"``).
    ``metadata["render_modes"]`` lists ``"human"`` only where a display exists (on a headless
    machine ``["rgb_array"]``, unless the env was made with ``"human"``), so Gymnasium's
    environment checker, which renders every declared mode, passes there without a warning.
    ``gymnasium.wrappers.RecordVideo`` works with ``rgb_array`` (video encoding needs moviepy:
    ``pip install "etc-gym[render]"``).

    ## Version History

    * v0: initial release.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 30}

    def __init__(
        self,
        plant: str | Plant = "example1",
        render_mode: str | None = None,
        manifold_order: int | None = None,
        render_window: float = 2.0,
        **kwargs: Any,
    ) -> None:
        self._history: EpisodeHistory | None = None
        self._renderer: Renderer | None = None
        if render_mode is not None:  # matplotlib is imported only by a rendering env
            from etc_gym.envs.rendering import check_render_mode

            check_render_mode(render_mode, self.metadata["render_modes"])
        self.plant = resolve_plant(plant, manifold_order)
        self.core = EventTriggeredCore(self.plant, EnvConfig.from_kwargs(kwargs))
        self.config = self.core.config
        self.codec = self.core.codec
        self.action_space = spaces.Discrete(2)
        self.observation_space = self.core.observation_space
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_modes": declared_render_modes(render_mode)}
        self._episode: BatchState | None = None  # the episode, a batch of one (core.step_single)
        self._ended: str | None = None  # how the episode ended ("terminated"/"truncated"), if it did
        if render_mode is not None:  # only a rendering env records its history
            self._history = EpisodeHistory(self.plant.n, self.dt, window=render_window)

    @property
    def dt(self) -> float:
        """Check period in seconds."""
        return self.core.dt

    @property
    def horizon(self) -> float:
        """Episode length in seconds."""
        return self.core.horizon

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        x0 = self._initial_state(options or {})
        batch = self.core.initial_batch(x0[None, :], [self.np_random])
        self._episode = batch
        self._ended = None
        info = {"time": 0.0, "lyapunov": float(self.core.lyapunov(batch)[0]), "initial_state": x0.copy()}
        if self._history is not None:
            self._history.clear()  # t_0 is an event
            self._history.append(0.0, x0, 0.0, float(self.core.threshold(x0[None, :])[0]), True)
            if self.render_mode == "human":
                self.render()
        return self.core.observe(batch)[0], info

    def _initial_state(self, options: dict[str, Any]) -> np.ndarray:
        return self.core.sample_initial_state(self.np_random, options)

    @property
    def _batch(self) -> BatchState | None:
        """The episode as a batch of one (read it, do not edit it)."""
        return self._episode

    def step(self, action):
        if self._episode is None:
            raise RuntimeError("call reset() before step()")
        if self._ended is not None:
            # Gymnasium's classic envs warn and keep stepping; past the end the state may have
            # diverged (observations outside the space), so this env stops instead.
            raise RuntimeError(f"the episode has ended (step returned {self._ended}=True): call reset() before step()")
        if not (type(action) is int and 0 <= action <= 1) and not (
            self.action_space.contains(action) or (np.ndim(action) == 0 and action in (0, 1))
        ):  # True and np.True_ are 1, as for Gymnasium's Discrete(2)
            raise InvalidInputError(f"action must be 0 (hold the last control) or 1 (update it), got {action!r}")
        obs, reward, terminated, truncated, info = self.core.step_single(self._episode, int(action))
        if self._history is not None:
            self._history.append(info["time"], self.state, info["error_v_norm"], info["threshold"], info["updated"])
            if self.render_mode == "human":
                self.render()
        if terminated or truncated:
            self._ended = "terminated" if terminated else "truncated"
        return obs, reward, terminated, truncated, info

    @property
    def state(self) -> np.ndarray:
        """Current plant state ``x`` (float64 copy)."""
        if self._episode is None:
            raise RuntimeError("call reset() first")
        return self._episode.state[0].copy()

    def render(self) -> np.ndarray | None:
        """The current frame (``rgb_array``), or draw it in a window (``human``); see ## Rendering."""
        from etc_gym.envs.rendering import Renderer, warn_no_render_mode

        if self.render_mode is None or self._history is None:
            warn_no_render_mode(self.spec.id if self.spec is not None else None, "make")
            return None
        if len(self._history) == 0:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            self._renderer = Renderer.for_plant(
                self.plant, self.dt, self.spec.id if self.spec is not None else None, self.metadata["render_fps"]
            )
        if self.render_mode == "rgb_array":
            return self._renderer.render_rgb(self._history)
        self._renderer.render_human(self._history)
        return None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None  # a matplotlib figure: made again on the next render()
        return state

    def close(self) -> None:
        """Close the render window, if any."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()
