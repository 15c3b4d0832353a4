"""The errors of trigger and checkpoint files: one ``TriggerFileError`` family, each message one
line.
"""

from __future__ import annotations

from etc_gym.errors import EtcGymError
from etc_gym.messages import one_line


class TriggerFileError(EtcGymError, ValueError):
    """A trigger or checkpoint file is missing, corrupt, unsafe, malformed, or made for another plant.

    Its message is one line of at most :data:`etc_gym.messages.MAX_MESSAGE_CHARS` characters, whatever the file holds.
    """

    def __init__(self, message: object = "") -> None:
        super().__init__(one_line(str(message)))


class SafeArchiveError(TriggerFileError):
    """A trigger or checkpoint archive is missing, corrupt, unsafe or malformed."""


class PickleRefusedError(SafeArchiveError):
    """The archive holds pickled data, which would run code on load; refused without the opt-in."""


class ArchiveTooLargeError(SafeArchiveError):
    """A member or the whole archive decompresses to more than the allowed size (zip bomb guard)."""


class SchemaError(SafeArchiveError):
    """A JSON field or an array has the wrong type, shape, dtype or value."""
