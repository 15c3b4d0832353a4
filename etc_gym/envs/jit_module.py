"""Generated source run as a module, kept in the trusted cache folder so that numba caches its
machine code on disk.
"""

from __future__ import annotations

import hashlib
import sys
import types
from typing import TYPE_CHECKING, Any

from etc_gym.atomic import atomic_write_text
from etc_gym.plants import cache

if TYPE_CHECKING:
    pass


def _module(text: str) -> tuple[dict[str, Any], bool]:
    """The namespace of the generated module ``text``, and whether numba may cache it on disk.

    In the trusted cache folder the text is kept as ``etc_gym_jit_<sha256>.py`` (written, or
    rewritten if the file's text differs); the module runs the text given here, compiled with the
    file's name, so numba's cache keys its machine code on that file.  Without the folder (refused
    or read-only) the text runs from memory and numba does not cache.
    """
    name = "etc_gym_jit_" + hashlib.sha256(text.encode()).hexdigest()[:32]
    folder = cache.code_folder("jit")
    path = None if folder is None else folder / f"{name}.py"
    if path is not None and cache.read_owned_text(path) != text:
        try:
            atomic_write_text(path, text)
        except OSError:
            path = None
    module = types.ModuleType(name)
    module.__file__ = str(path) if path is not None else f"<{name}>"
    sys.modules[name] = module  # numba looks the module up by name when it loads from its cache
    exec(compile(text, module.__file__, "exec"), module.__dict__)
    return module.__dict__, path is not None
