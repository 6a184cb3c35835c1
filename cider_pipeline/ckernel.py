"""Loading the optional compiled kernels (``fuse/_fusekernel.c``, ``model/engine/_agckernel.c``) with ctypes.

``setup.py`` builds each as an *optional* extension: where no C compiler is found the install
still succeeds and the code runs its numpy / torch path instead, slower, with the same results
(bit for bit for fusion, to float32 rounding for the cost volume; see their tests).  An
environment variable set to ``0`` chooses that path even where a kernel is built.

No numpy, torch or Python objects cross the boundary: the functions take data pointers, and
ctypes releases the GIL for each call, so callers run them in threads.
"""
from __future__ import annotations

import ctypes
import importlib.util
import logging
import os

logger = logging.getLogger("cider")


def disabled(env: str) -> bool:
    """Whether the environment variable ``env`` switches its kernel off (0, no, false, off)."""
    return os.environ.get(env, "1").strip().lower() in ("0", "no", "false", "off")


def load(module: str, version_symbol: str, version: int, env: str) -> ctypes.CDLL | None:
    """The built extension ``module`` (e.g. ``cider_pipeline.fuse._fusekernel``) as a ctypes library,
    or None: not built, switched off by ``env``, or of another interface version than
    ``version`` (what its ``version_symbol()`` returns: a stale build beside a changed source)."""
    if disabled(env):
        return None
    spec = importlib.util.find_spec(module)  # locates the file, imports nothing
    if spec is None or not spec.origin:
        logger.debug("%s is not built; the numpy / torch path runs", module)
        return None
    try:
        lib = ctypes.CDLL(spec.origin)
        getattr(lib, version_symbol).restype = ctypes.c_int
        found = getattr(lib, version_symbol)()
        if found != version:
            raise OSError(f"version {found}, expected {version}: a stale build; reinstall (pip install -e .)")
        return lib
    except (OSError, AttributeError) as e:  # a broken or foreign build: the other path gives the same
        logger.warning("the compiled kernel %s does not load (%s); the numpy / torch path runs", spec.origin, e)
        return None
