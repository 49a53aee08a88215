"""A persistent JAX compilation cache: a second `qsrk filter` (fit, sample, ...) on the same shapes loads the
compiled programs from disk instead of compiling them again.

Where: the folder in $QSRK_COMPILATION_CACHE when that is a path, else $XDG_CACHE_HOME/qsr-kinematics/jax
(XDG_CACHE_HOME defaults to ~/.cache). Off: QSRK_COMPILATION_CACHE=0 (or off, false, no). JAX writes the
folder on the first compile that is slow enough to keep; deleting it is always safe.

The `qsrk` command line turns the cache on for every command (`enable_for_process`) without importing JAX:
commands that never compute with JAX stay fast. Library users call `enable_compilation_cache()`.
"""

from __future__ import annotations

import os
import sys
from collections.abc import MutableMapping
from pathlib import Path

ENV = "QSRK_COMPILATION_CACHE"
OFF = ("0", "off", "false", "no")
# JAX keeps only programs that took at least this long to compile (its default, 1 s, would skip most of
# the engine's programs on a small table, whose compiles take 0.1-0.5 s each but add up to seconds).
MIN_COMPILE_SECONDS = 0.05


def cache_dir(environ: MutableMapping[str, str] = os.environ) -> Path | None:
    """The cache folder that $QSRK_COMPILATION_CACHE asks for; None when it turns the cache off."""
    value = environ.get(ENV)
    if value is not None and value.strip().lower() in OFF + ("",):
        return None
    if value:
        return Path(value).expanduser()
    base = environ.get("XDG_CACHE_HOME") or str(Path("~/.cache").expanduser())
    return Path(base) / "qsr-kinematics" / "jax"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Turn the persistent cache on in this process (imports JAX); call it before the first compile.

    path: the folder; default `cache_dir()` (the environment's choice, None when it turns the cache off).
    Returns the folder used, or None.
    """
    import jax

    folder = Path(path).expanduser() if path is not None else cache_dir()
    if folder is None:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    return folder


def enable_for_process(environ: MutableMapping[str, str] = os.environ) -> Path | None:
    """The CLI's switch: the cache for whatever JAX this process (and its worker processes) imports later.

    Sets JAX's own environment variables, which JAX reads when it is imported, so nothing is imported here;
    a JAX_COMPILATION_CACHE_DIR the user set wins. When JAX is imported already (the CLI called from Python),
    it goes through jax.config instead, unless a cache folder is configured there.
    """
    folder = cache_dir(environ)
    if folder is None:
        return None
    if "jax" in sys.modules:
        import jax

        if jax.config.jax_compilation_cache_dir:
            return Path(jax.config.jax_compilation_cache_dir)
        return enable_compilation_cache(folder)
    environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(folder))
    environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", str(MIN_COMPILE_SECONDS))
    return Path(environ["JAX_COMPILATION_CACHE_DIR"])
