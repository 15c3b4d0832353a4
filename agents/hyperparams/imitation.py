"""The settings of learning an event-level trigger from a planner (:mod:`etc_gym.agents.imitation`).

Each built-in plant's module may give them as ``imitation`` of its
:class:`~etc_gym.plants.builtin.BuiltinPlant`: plain keywords of :class:`ImitationSettings`, with
``ppo`` the :class:`~etc_gym.agents.hyperparams.PPOHyperparams` keywords (``decisions="event"``) of
the learner: its env (action grid, features), its network and the PPO fine-tuning.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from etc_gym.agents.hyperparams.base import PPOHyperparams
from etc_gym.checks import integer, non_negative_number, positive_number, short_repr
from etc_gym.errors import InvalidInputError

__all__ = ["ImitationSettings", "MAX_EPISODES"]

MAX_EPISODES = 1_000_000
"""Most expert episodes (or DAgger episodes per round, or extra first decisions)."""


@dataclass(frozen=True)
class ImitationSettings:
    """Everything that configures learning an event-level trigger from a planner.

    :param plant: plant name.
    :param ppo: the learner's :class:`PPOHyperparams` (``decisions="event"``): its training env
        (action grid, features, shield, reward), its network and the PPO fine-tuning;
        ``total_timesteps`` is the fine-tuning's budget in decisions (see ``finetune``).
    :param expert: the rule name of the expert (a hold trigger: ``robust_planner``,
        ``certified_planner``); :param expert_settings: its keywords of ``make_rule``.
    :param episodes: expert episodes (every decision of each labelled).
    :param first_decisions: extra starts whose first decision alone is labelled (where the
        deviation ``D`` is decided: one expert call each).
    :param first_weight: weight of the first decisions in the cloning loss.
    :param dagger_rounds: DAgger rounds after cloning: the clone runs ``dagger_episodes``
        episodes, the expert labels the decisions it meets, the clone is trained again on all data.
    :param dagger_episodes: episodes per DAgger round.
    :param epochs: passes of the cloning loop over the data; :param batch_size: its minibatch;
        :param learning_rate: its Adam step size.
    :param value_epochs: passes fitting the value network to the data's discounted returns
        (before PPO; 0: none).
    :param finetune: fine-tune the clone with PPO for ``ppo.total_timesteps`` decisions (False:
        the clone is the trigger).
    :param notes: free text.
    """

    plant: str
    ppo: PPOHyperparams
    expert: str = "robust_planner"
    expert_settings: dict[str, Any] = field(default_factory=lambda: {"copies": 0, "fine_integrator": False})
    episodes: int = 400
    first_decisions: int = 0
    first_weight: float = 1.0
    dagger_rounds: int = 0
    dagger_episodes: int = 100
    epochs: int = 40
    batch_size: int = 256
    learning_rate: float = 1e-3
    value_epochs: int = 40
    finetune: bool = True
    notes: str = ""

    def __post_init__(self) -> None:
        if isinstance(self.ppo, dict):
            object.__setattr__(self, "ppo", PPOHyperparams(plant=self.plant, **self.ppo))
        if not isinstance(self.ppo, PPOHyperparams):
            raise InvalidInputError(f"ppo must be PPOHyperparams keywords, got {short_repr(self.ppo)}")
        if self.ppo.plant != self.plant:
            raise InvalidInputError(f"ppo is for plant {self.ppo.plant!r}, not {self.plant!r}")
        if self.ppo.decisions != "event":
            raise InvalidInputError("the learner of a planner decides once per update: ppo needs decisions='event'")
        if not isinstance(self.expert, str) or not self.expert:
            raise InvalidInputError(f"expert must be a rule name, got {short_repr(self.expert)}")
        if not isinstance(self.expert_settings, dict):
            raise InvalidInputError(
                f"expert_settings must be an object of keywords, got {short_repr(self.expert_settings)}"
            )
        integer(self.episodes, "episodes", minimum=1, maximum=MAX_EPISODES)
        for name in ("first_decisions", "dagger_rounds", "dagger_episodes", "value_epochs"):
            integer(getattr(self, name), name, minimum=0, maximum=MAX_EPISODES)
        integer(self.epochs, "epochs", minimum=1, maximum=100_000)
        integer(self.batch_size, "batch_size", minimum=1, maximum=2**31 - 1)
        positive_number(self.learning_rate, "learning_rate")
        non_negative_number(self.first_weight, "first_weight")
        if self.dagger_rounds and not self.dagger_episodes:
            raise InvalidInputError("dagger_rounds need dagger_episodes >= 1")
        if not isinstance(self.finetune, bool):
            raise InvalidInputError(f"finetune must be true or false, got {short_repr(self.finetune)}")
        if not isinstance(self.notes, str):
            raise InvalidInputError(f"notes must be text, got {type(self.notes).__name__}")

    def with_overrides(self, **overrides: Any) -> ImitationSettings:
        """A copy with the given fields replaced (``None`` values ignored); ``ppo`` may be a dict of
        :class:`PPOHyperparams` overrides.

        :raises ValueError: a name that is not a field.
        """
        names = {f.name for f in fields(self)}
        unknown = set(overrides) - names
        if unknown:
            raise InvalidInputError(f"unknown imitation setting(s) {sorted(unknown)}; allowed: {sorted(names)}")
        changes = {k: v for k, v in overrides.items() if v is not None}
        if isinstance(changes.get("ppo"), dict):
            changes["ppo"] = self.ppo.with_overrides(**changes["ppo"])
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of every field (``ppo`` as :meth:`PPOHyperparams.to_dict`)."""
        data = asdict(self)
        data["ppo"] = self.ppo.to_dict()
        return data
