"""Generated source run as a module, kept in the trusted cache folder so that numba caches its
machine code on disk.

numba keeps a cached function in the folder ``__pycache__`` beside the module's file (or, when
``NUMBA_CACHE_DIR`` is set, in a subfolder of that folder named after the module's folder), and
*unpickles* what it finds there when the function is next compiled.  So that folder is generated
code too: it is created owner-only before numba would create it (numba uses the process's umask:
mode 777 under ``umask 000``), and used only when it, and ``NUMBA_CACHE_DIR`` if set, are the
user's and writable by no one else (:func:`etc_gym.plants.cache.trusted_subfolder`,
:func:`~etc_gym.plants.cache.trusted_external_folder`).  Where refused, the module runs from memory
and numba does not cache (a :class:`~etc_gym.plants.cache.CacheWarning` says why).
"""

from __future__ import annotations

import hashlib
import os
import sys
import tempfile
import types
from pathlib import Path
from typing import Any

from etc_gym.atomic import atomic_write_text
from etc_gym.plants import cache

__all__ = ["run_module"]


def _numba_cache_folder(folder: Path) -> Path | None:
    """The folder numba will read and write the cache of a module kept in ``folder``, created and
    checked (owner-only, writable by no one else, writable by us), or None (with a warning) if refused."""
    try:
        from numba.core import caching, config

        root = getattr(config, "CACHE_DIR", "")
        if root:  # numba's UserProvidedCacheLocator: <NUMBA_CACHE_DIR>/<folder's name>_<sha1 of its path>
            base = cache.trusted_external_folder(Path(root), "NUMBA_CACHE_DIR")
            probe = os.path.join(os.path.abspath(folder), "module.py")
            numba_folder = cache.trusted_subfolder(base, caching._CacheLocator.get_suitable_cache_subpath(probe))
        else:  # numba's InTreeCacheLocator: __pycache__ beside the module
            numba_folder = cache.trusted_subfolder(folder, "__pycache__")
        tempfile.TemporaryFile(dir=numba_folder).close()  # numba falls back to other folders where it cannot write
    except OSError as exc:
        cache.warn_refused(exc)
        return None
    except (ImportError, AttributeError, TypeError) as exc:  # another numba: no disk cache rather than a guess
        cache.warn_refused(OSError(f"numba's cache folder cannot be found ({type(exc).__name__}: {exc})"))
        return None
    return numba_folder


def run_module(text: str) -> tuple[dict[str, Any], bool]:
    """The namespace of the generated module ``text``, and whether numba may cache it on disk.

    In the trusted cache folder the text is kept as ``etc_gym_jit_<sha256>.py`` (written, or
    rewritten if the file's text differs); the module runs the text given here, compiled with the
    file's name, so numba's cache keys its machine code on that file.  Without the folder, or
    without a trusted folder for numba's cache files (refused or read-only), the text runs from
    memory and numba does not cache.
    """
    name = "etc_gym_jit_" + hashlib.sha256(text.encode()).hexdigest()[:32]
    folder = cache.code_folder("jit")
    if folder is not None and _numba_cache_folder(folder) is None:
        folder = None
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
