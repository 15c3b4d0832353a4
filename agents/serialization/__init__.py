"""Pickle-free trigger and checkpoint files for Stable-Baselines3 PPO: loading one executes no code.

Why: ``PPO.load`` unpickles the ``data`` member of an SB3 zip (base64 cloudpickle entries
marked ``":serialized:"``) and its ``*.pth`` members (``torch.load``), so a tampered trigger or
checkpoint runs arbitrary code when it is loaded.  The formats here hold only JSON and ``.npy``
arrays read with ``np.load(allow_pickle=False)``; the SB3 objects are rebuilt from the JSON
settings (only SB3's ``ActorCriticPolicy`` with a named activation and Adam can be stored).

Trigger archive (:func:`save_trigger_archive` / :func:`load_trigger_archive`; written by
:meth:`etc_gym.agents.LearnedTrigger.save`), a zip holding:

* ``trigger.json``: format, version, plant, observation_dim, observation space bounds,
  action n, policy settings (net_arch, activation name, ortho_init, log_std_init,
  share_features_extractor, normalize_images, optimizer name and kwargs) and metadata;
* ``policy.npz``: the policy ``state_dict`` (float32 arrays, one per tensor);
* ``normalization.npz`` (optional): ``mean``, ``var`` (float64, shape ``(d,)``),
  ``epsilon``, ``clip`` (float64 scalars).

Checkpoint archive (:func:`save_checkpoint_archive` / :func:`load_checkpoint_archive`; written
by :func:`etc_gym.agents.checkpoint.save_checkpoint`), a zip holding:

* ``checkpoint.json``: the above settings plus every PPO hyperparameter (learning rate and clip
  schedules as constant or linear), counters (num_timesteps, _total_timesteps, _n_updates,
  _episode_num, _current_progress_remaining), Adam ``param_groups``, the episode-info buffers,
  VecNormalize settings, the RNG state of Python's ``random`` and the caller's ``run_state``;
* ``policy.npz``; ``optimizer.npz`` (Adam ``state`` tensors, keys ``"<param index>.<name>"``);
* ``normalization.npz`` (optional): VecNormalize ``obs_mean, obs_var, obs_count, ret_mean,
  ret_var, ret_count, returns``;
* ``resume.npz``: ``_last_obs``, ``_last_episode_starts`` (and ``_last_original_obs``), torch
  and numpy global RNG states (used only with ``force_reset=False`` / ``restore_rng=True``).

Pickle-bearing archives (a plain SB3 zip, the legacy etc-gym trigger or checkpoint with
``model.zip``, any ``*.pth``/``*.pkl``/``data`` member or pickled bytes) are refused with
:class:`PickleRefusedError` unless ``allow_pickle=True`` is passed, which is **only for files
you trust**: it runs ``PPO.load``, i.e. unpickling.

Every read is bounded: per-member and total uncompressed sizes are checked from
``ZipInfo.file_size`` before anything is decompressed (outer archive and the zips inside
``.npz`` members), and again while reading in chunks.

Every error is a :class:`TriggerFileError` (an :class:`~etc_gym.errors.EtcGymError` and a ``ValueError``): the command line prints it as
``error: ...`` and exits 2.

The package has one module per job: :mod:`.errors`, :mod:`.safe_zip` (bounded zip reading),
:mod:`.schema` (typed JSON readers), :mod:`.sb3_codec` (SB3 objects to JSON and arrays),
:mod:`.trigger_file` and :mod:`.checkpoint_file`; the names of the two formats are importable from here.
"""

from __future__ import annotations

from etc_gym.agents.serialization.checkpoint_file import (
    CHECKPOINT_FORMAT,
    CheckpointArchive,
    load_checkpoint_archive,
    read_checkpoint_run_state,
    save_checkpoint_archive,
)
from etc_gym.agents.serialization.checkpoint_file import CHECKPOINT_MEMBERS as CHECKPOINT_MEMBERS
from etc_gym.agents.serialization.errors import (
    ArchiveTooLargeError,
    PickleRefusedError,
    SafeArchiveError,
    SchemaError,
    TriggerFileError,
)
from etc_gym.agents.serialization.safe_zip import DEFAULT_MAX_MEMBER_BYTES, DEFAULT_MAX_TOTAL_BYTES
from etc_gym.agents.serialization.sb3_codec import ACTIVATIONS as ACTIVATIONS
from etc_gym.agents.serialization.sb3_codec import MAX_EPOCHS as MAX_EPOCHS
from etc_gym.agents.serialization.sb3_codec import MAX_ROLLOUT_BYTES as MAX_ROLLOUT_BYTES
from etc_gym.agents.serialization.sb3_codec import MAX_WEIGHT_MAGNITUDE as MAX_WEIGHT_MAGNITUDE
from etc_gym.agents.serialization.sb3_codec import OPTIMIZERS as OPTIMIZERS
from etc_gym.agents.serialization.sb3_codec import normalization_from_vec_normalize
from etc_gym.agents.serialization.sb3_codec import policy_parameter_count as policy_parameter_count
from etc_gym.agents.serialization.sb3_codec import policy_shapes as policy_shapes
from etc_gym.agents.serialization.sb3_codec import rollout_buffer_bytes as rollout_buffer_bytes
from etc_gym.agents.serialization.schema import FORMAT_VERSION
from etc_gym.agents.serialization.trigger_file import (
    TRIGGER_FORMAT,
    OldTriggerFile,
    TriggerArchive,
    convert_legacy_trigger,
    describe_old_trigger,
    load_trigger_archive,
    save_trigger_archive,
)
from etc_gym.agents.serialization.trigger_file import TRIGGER_MEMBERS as TRIGGER_MEMBERS

__all__ = [
    "TRIGGER_FORMAT",
    "CHECKPOINT_FORMAT",
    "FORMAT_VERSION",
    "DEFAULT_MAX_MEMBER_BYTES",
    "DEFAULT_MAX_TOTAL_BYTES",
    "TriggerFileError",
    "SafeArchiveError",
    "PickleRefusedError",
    "ArchiveTooLargeError",
    "SchemaError",
    "TriggerArchive",
    "CheckpointArchive",
    "save_trigger_archive",
    "load_trigger_archive",
    "save_checkpoint_archive",
    "load_checkpoint_archive",
    "convert_legacy_trigger",
    "describe_old_trigger",
    "OldTriggerFile",
    "read_checkpoint_run_state",
    "normalization_from_vec_normalize",
]
