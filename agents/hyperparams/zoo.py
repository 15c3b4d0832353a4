"""RL Zoo (``rl_zoo3``) hyperparameters generated from :mod:`etc_gym.agents.hyperparams`.

The shipped file ``ppo.yml`` beside this module (``agents/hyperparams/ppo.yml`` in a checkout,
``etc_gym/agents/hyperparams/ppo.yml`` in an installed package) is :func:`zoo_yaml` of the plants it
lists, the paper's among them (a test keeps them equal); ``python -m etc_gym.agents.hyperparams.zoo
--write`` regenerates it for every built-in plant.  A built-in plant added since has no entry in it
until then, and needs none: :func:`conf_file` (what :func:`zoo_commands` names) is then a file of
every plant's entries written to the cache folder.  Its entries are keyed
by the ``-Train-v0`` ids, whose registered settings are the training settings (check period,
horizon, reward weights) and whose ``max_episode_steps`` makes episodes end; ``env_kwargs``
repeats those settings so the file says what is trained.  A plant's event-level entry (one
decision per update) is keyed by its ``-Events-v0`` id and generated from its ``ppo_events``
(:data:`~etc_gym.agents.hyperparams.EVENT_HYPERPARAMS`): ``env_kwargs`` holds the event-level
settings (``shield_rho``, ``hold_mode``, ``lookahead``, the longest hold ``max_hold`` spelled
out, so training and evaluation envs have the same action grid and observation space) and the
training settings.

Ids in the zoo's commands (rl_zoo3 2.9.2): ``rl_zoo3.train`` accepts only ids already in the
registry, so it takes the plain id with ``--gym-packages etc_gym`` (and the default ``--vec-env
dummy``: ``subproc`` workers started by forkserver do not import etc-gym); ``rl_zoo3.enjoy`` the
same; ``rl_zoo3.record_video`` has no ``--gym-packages`` and looks every id (the ``etc_gym:`` form
too) up in the registry first, so it runs under ``runpy`` in a process that imported etc-gym.

Training and evaluation are separated as the zoo expects: the YAML holds the training settings
(``env_kwargs``, ``n_envs``, ``normalize``, ``policy_kwargs``, PPO's arguments, ``n_timesteps``),
and the evaluation settings go on the command line as ``--eval-env-kwargs`` (the zoo reads them
only there): the paper's check period and horizon with the training reward weights, and
``max_episode_steps`` lifted to the paper horizon's step count.  :func:`zoo_commands` gives the
train, enjoy and record_video commands; ``python -m etc_gym.agents.hyperparams.zoo`` prints them.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shlex
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from etc_gym.agents.hyperparams import EVENT_HYPERPARAMS, HYPERPARAMS
from etc_gym.agents.hyperparams.base import PPOHyperparams
from etc_gym.atomic import atomic_write_text
from etc_gym.envs.registration import BUILTIN_IDS, PLANT_OF_ID, TRAIN_PLANT_OF_ID
from etc_gym.errors import InvalidInputError
from etc_gym.plants.cache import trusted_folder
from etc_gym.plants.registry import get_plant

__all__ = [
    "YAML_PATH",
    "zoo_id",
    "zoo_entry",
    "eval_env_kwargs",
    "zoo_yaml",
    "shipped_plants",
    "conf_file",
    "zoo_commands",
    "main",
]

YAML_PATH = Path(__file__).with_name("ppo.yml")
"""The shipped RL Zoo file (``-conf`` / ``--conf-file`` of ``rl_zoo3.train``)."""


def _train_id(plant: str) -> str:
    return {p: env_id for env_id, p in TRAIN_PLANT_OF_ID.items()}[plant]


def _paper_id(plant: str) -> str:
    return {p: env_id for env_id, p in PLANT_OF_ID.items()}[plant]


def _events_id(plant: str) -> str | None:
    """The plant's ``-Events-v0`` id, or None for a plant without one."""
    return {p: env_id for env_id, p in BUILTIN_IDS["events"].items()}.get(plant)


def zoo_id(hp: PPOHyperparams) -> str:
    """The id a plant's zoo entry is keyed by: its ``-Train-v0`` id, or (``decisions="event"``)
    its ``-Events-v0`` id.

    :raises KeyError: an event-level entry of a plant without an ``-Events-v0`` id.
    """
    if hp.decisions != "event":
        return _train_id(hp.plant)
    env_id = _events_id(hp.plant)
    if env_id is None:
        raise KeyError(f"plant {hp.plant!r} has no -Events-v0 id")
    return env_id


def _train_settings(hp: PPOHyperparams) -> dict[str, Any]:
    """The keywords of the training env: the reward's and ``train_env``; event level, first the
    event-level settings as :func:`etc_gym.agents.make_event_training_env` gets them, the
    longest hold in seconds spelled out (its default is half the env's horizon, which the
    evaluation env changes)."""
    if hp.decisions != "event":
        return {"update_cost": hp.update_cost, **hp.train_env}
    horizon = float(hp.train_env.get("horizon", get_plant(hp.plant).task.horizon))
    settings: dict[str, Any] = {"update_cost": hp.update_cost, "shield_rho": hp.shield_rho, "hold_mode": hp.hold_mode}
    if hp.hold_count is not None:
        settings["hold_count"] = hp.hold_count
    settings["max_hold"] = float(hp.max_hold) if hp.max_hold is not None else 0.5 * horizon
    settings["lookahead"] = hp.lookahead
    return {**settings, **hp.train_env}


def zoo_entry(hp: PPOHyperparams) -> dict[str, Any]:
    """One plant's entry of the zoo's ``ppo.yml`` (the zoo's key names and conventions)."""
    return {
        "n_envs": hp.n_envs,
        "n_timesteps": hp.total_timesteps,
        "policy": "MlpPolicy",
        "n_steps": hp.n_steps,
        "batch_size": hp.batch_size,
        "n_epochs": hp.n_epochs,
        "learning_rate": hp.learning_rate,
        "gamma": hp.gamma,
        "gae_lambda": hp.gae_lambda,
        "clip_range": hp.clip_range,
        "ent_coef": hp.ent_coef,
        "vf_coef": hp.vf_coef,
        "max_grad_norm": hp.max_grad_norm,
        # The zoo adds gamma itself and evaluates with norm_reward=False, training=False.
        "normalize": (
            f"dict(norm_obs={hp.normalize_observation}, norm_reward={hp.normalize_reward}, "
            f"clip_obs={hp.clip_observation!r})"
        ),
        "policy_kwargs": f"dict(net_arch={list(hp.net_arch)}, activation_fn=nn.Tanh)",
        "env_kwargs": _train_settings(hp),
    }


def eval_env_kwargs(hp: PPOHyperparams) -> dict[str, Any]:
    """Evaluation settings for ``--eval-env-kwargs``: the paper's check period and horizon, the
    training reward weights, and the step limit of the paper horizon."""
    task = get_plant(hp.plant).task
    dt, horizon = float(task.dt), float(task.horizon)
    if hp.decisions == "event":  # the ids have no step limit: the horizon ends an episode
        return {**_train_settings(hp), "dt": dt, "horizon": horizon}
    return {
        **_train_settings(hp),
        "dt": dt,
        "horizon": horizon,
        "max_episode_steps": int(math.ceil(horizon / dt - 1e-9)),
    }


def _scalar(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # YAML 1.1 floats need a dot: 0.01, 10.0, 3e-4 -> 0.0003
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


def _kwargs_arg(kwargs: dict[str, Any]) -> str:
    """``key:value`` words for the zoo's ``--env-kwargs`` (it evaluates each value as Python),
    quoted for a POSIX shell where needed (a text value: ``'hold_mode:"fraction"'``)."""
    words = (f"{key}:{json.dumps(value) if isinstance(value, str) else repr(value)}" for key, value in kwargs.items())
    return " ".join(shlex.quote(word) for word in words)


def _event_entries(plants: Iterable[str]) -> list[PPOHyperparams]:
    """The event-level hyperparameters of ``plants`` that have an ``-Events-v0`` id."""
    return [EVENT_HYPERPARAMS[p] for p in plants if p in EVENT_HYPERPARAMS and _events_id(p) is not None]


def zoo_yaml(plants: Iterable[str] | None = None) -> str:
    """The text of ``ppo.yml`` with the entries of ``plants`` (default: every built-in plant with
    hyperparameters, in the registry's order): their per-check entries, then the event-level ones
    of those with ``ppo_events``."""
    lines = [
        "# RL Zoo (rl_zoo3) hyperparameters for etc-gym, generated by etc_gym.agents.hyperparams.zoo",
        "# from etc_gym.agents.hyperparams (do not edit: python -m etc_gym.agents.hyperparams.zoo --write).",
        "# Train:  python -m rl_zoo3.train --algo ppo --env <id> --gym-packages etc_gym -conf <this file> \\",
        "#             --eval-env-kwargs <the entry's eval line>",
        "# Evaluation settings are not read from this file by the zoo: pass them with --eval-env-kwargs.",
    ]
    chosen = list(HYPERPARAMS if plants is None else plants)
    for hp in [*(HYPERPARAMS[plant] for plant in chosen), *_event_entries(chosen)]:
        plant = hp.plant
        lines.append("")
        if hp.decisions == "event":
            lines.append(
                f"# {plant}, event level (one decision per update, behind the shield): train at its ppo_events "
                f"settings, evaluate at {_paper_id(plant)}'s check period and horizon"
            )
        else:
            lines.append(
                f"# {plant}: train at the -Train-v0 settings, evaluate on {_paper_id(plant)}'s check period and horizon"
            )
        lines.append(f"# eval: --eval-env-kwargs {_kwargs_arg(eval_env_kwargs(hp))}")
        lines.append(f'"{zoo_id(hp)}":')
        for key, value in zoo_entry(hp).items():
            if isinstance(value, dict):
                lines.append(f"  {key}:")
                lines.extend(f"    {k}: {_scalar(v)}" for k, v in value.items())
            else:
                lines.append(f"  {key}: {_scalar(value)}")
    return "\n".join(lines) + "\n"


def shipped_plants(path: Path | None = None) -> list[str]:
    """The plants with an entry in the zoo file ``path`` (None: the shipped :data:`YAML_PATH`), in
    its order; a key that is no built-in plant's ``-Train-v0`` id is skipped."""
    keys = re.findall(r'^"([^"]+)":$', (YAML_PATH if path is None else path).read_text(), re.M)
    return [TRAIN_PLANT_OF_ID[key] for key in keys if key in TRAIN_PLANT_OF_ID]


def conf_file(plant: str) -> Path:
    """A zoo file with ``plant``'s entry: the shipped :data:`YAML_PATH` when it has one, else (a
    built-in plant added since the file was generated) the entries of every plant written to
    ``<cache>/zoo/ppo.yml`` (an owner-only folder: the zoo evaluates the file's ``normalize`` and
    ``policy_kwargs``).

    :raises InvalidInputError: a plant without PPO hyperparameters (the zoo has no entry for it).
    """
    if plant not in HYPERPARAMS:
        raise InvalidInputError(f"no PPO hyperparameters for plant {plant!r}; known plants: {sorted(HYPERPARAMS)}")
    if plant in shipped_plants():
        return YAML_PATH
    path = trusted_folder("zoo") / "ppo.yml"
    atomic_write_text(path, zoo_yaml())
    return path


def zoo_commands(
    plant: str, conf: str | Path | None = None, timesteps: int | None = None, decisions: str = "check"
) -> dict[str, str]:
    """The ``rl_zoo3`` train, enjoy and record_video commands for a built-in plant, and (per-check
    triggers) the etc-gym commands that convert the zoo's run to a trigger file and evaluate it.

    ``enjoy`` and ``evaluate`` run at the paper's settings, ``record_video`` at the training
    settings: it loads the model with its env, and SB3 refuses an env whose observation bounds
    differ from the model's (the bound of the time since the last update is the horizon, and the
    paper's horizon is not always the training one).  ``conf``: the zoo file (default:
    :func:`conf_file` of the plant).  ``decisions="event"``: the commands of the plant's
    ``-Events-v0`` entry (train, enjoy, record_video: a video of one frame per decision; the zoo's
    event-level model is not converted, etc-gym's own event-level training writes trigger files,
    ``etc-gym train --event-timesteps``).

    :raises KeyError: a plant without an entry at that decision level.
    :raises InvalidInputError: ``decisions`` other than ``"check"`` or ``"event"``.
    """
    if decisions not in ("check", "event"):
        raise InvalidInputError(f"decisions must be 'check' or 'event', got {decisions!r}")
    hp = (EVENT_HYPERPARAMS if decisions == "event" else HYPERPARAMS)[plant]
    env_id = zoo_id(hp)
    conf = conf_file(plant) if conf is None else conf
    evaluation = _kwargs_arg(eval_env_kwargs(hp))
    steps = f" -n {timesteps}" if timesteps else ""
    run = env_id.replace("/", "-")  # the zoo's folder name for the id
    common = f"--algo ppo --env {env_id} --gym-packages etc_gym"
    frames = 100 if decisions == "event" else 1000  # a frame per decision: 100 is some 5 episodes
    commands = {
        "train": f"python -m rl_zoo3.train {common} -conf {conf}{steps} --eval-env-kwargs {evaluation}",
        "enjoy": f"python -m rl_zoo3.enjoy {common} -f logs/ --env-kwargs {evaluation}",
        # record_video has no --gym-packages and looks the id up in the registry before making
        # the env (even the etc_gym: form fails): run it in a process that imported etc-gym.
        "record_video": (
            "python -c \"import runpy, etc_gym; runpy.run_module('rl_zoo3.record_video', run_name='__main__')\" "
            f"--algo ppo --env {env_id} -f logs/ -n {frames} --env-kwargs {_kwargs_arg(_train_settings(hp))}"
        ),
    }
    if decisions == "event":
        return commands
    return {
        **commands,
        # The zoo's model and statistics are pickles: convert them once (you trained them), then
        # evaluate the trigger with etc-gym at the paper's settings beside the analytic rules.  The
        # final model <run>.zip and its statistics are what every zoo run writes at its end
        # (best_model.zip only exists after an evaluation, which a short run may not reach).
        "convert": (
            f"etc-gym convert-trigger logs/ppo/{run}_1/{run}.zip zoo_trigger_{plant}.zip --plant {plant} "
            f"--vecnormalize logs/ppo/{run}_1/{run}/vecnormalize.pkl --trust"
        ),
        "evaluate": f"etc-gym evaluate --model zoo_trigger_{plant}.zip",
    }


def main(argv: list[str] | None = None) -> int:
    """Print the YAML path and the commands, or ``--write`` / ``--check`` the shipped file."""
    parser = argparse.ArgumentParser(description="RL Zoo hyperparameters of etc-gym")
    parser.add_argument("--write", action="store_true", help="regenerate the shipped ppo.yml for every built-in plant")
    parser.add_argument(
        "--check", action="store_true", help="fail if an entry of the shipped ppo.yml is not the generated one"
    )
    args = parser.parse_args(argv)
    if args.write:
        YAML_PATH.write_text(zoo_yaml())
        print(f"wrote {YAML_PATH}")
        return 0
    listed = shipped_plants()
    if args.check:
        ok = YAML_PATH.read_text() == zoo_yaml(listed)
        print(f"{YAML_PATH}: {'up to date' if ok else 'OUT OF DATE (run with --write)'}")
        missing = [plant for plant in HYPERPARAMS if plant not in listed]
        if ok and missing:
            print(f"(no entry for {missing}: the zoo commands write a file with them; --write adds them)")
        return 0 if ok else 1
    for plant in HYPERPARAMS:
        print(f"# {plant}: hyperparameter file {conf_file(plant)}")
        for name, command in zoo_commands(plant).items():
            print(f"# {plant} {name}\n{command}")
    for hp in _event_entries(HYPERPARAMS):
        for name, command in zoo_commands(hp.plant, decisions="event").items():
            print(f"# {hp.plant} event level {name}\n{command}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
