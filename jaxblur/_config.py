"""Numerical configuration applied when jaxblur's numerical code is imported.

jaxblur fits sub-pixel geometry (0.01 px is 4 µm at 1 m): float32 loses that in the
ray–plane intersection, so importing any module of jaxblur that computes with JAX turns on
``jax_enable_x64`` (the lowest of them, `rotation`, `autodiff`, `render` and `relax`,
import this module first; so does ``import jaxblur`` where JAX is already imported). Set the
environment variable ``JAXBLUR_NO_X64=1`` before importing to leave JAX's setting alone;
every function then follows the dtype of its inputs.

`enable_compile_cache` (called by the `jaxblur` command, not on import) keeps compiled
functions, and the fit's traced programs, on disk between processes.
"""

import os
import warnings
from pathlib import Path

import jax

if os.environ.get("JAXBLUR_NO_X64", "") not in ("1", "true", "True"):
    jax.config.update("jax_enable_x64", True)


def _default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxblur" / "xla"


# The cache keeps at most this many bytes (least recently used entries go first): a
# capture's fit leaves ~3 MB (one crop size), so this holds a few hundred crop sizes.
CACHE_MAX_BYTES = 2**30


def enable_compile_cache(folder: str | os.PathLike | None = None) -> Path | None:
    """Keep compiled functions on disk (JAX's persistent compilation cache), and beside
    them the fit's traced programs (`jaxblur._exported`), so that a new process that fits
    crops of a size already seen loads the fit instead of tracing and compiling it again:
    `jaxblur fit` on a 3-dot capture, 44 s cold, 13 s from the cache (docs/results.md).
    The `jaxblur` command calls this.

    `folder` None: the environment variable ``JAXBLUR_CACHE_DIR`` if set (empty: no
    cache), else ``$XDG_CACHE_HOME/jaxblur/xla`` (``~/.cache/jaxblur/xla``). A cache
    folder that JAX was already given (``JAX_COMPILATION_CACHE_DIR``) is kept. Every
    compilation is cached, however short (the fit's many small ones add up to a third
    of the time saved). Returns the folder in use, or None (disabled, or the folder
    cannot be created: a warning says so and nothing else changes). The folder is
    trusted code: keep it private (JAX's warning on `set_cache_dir`)."""
    if jax.config.jax_compilation_cache_dir:
        return Path(jax.config.jax_compilation_cache_dir)
    if folder is None:
        env = os.environ.get("JAXBLUR_CACHE_DIR")
        if env is not None and not env.strip():
            return None
        folder = env or _default_cache_dir()
    folder = Path(folder).expanduser()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        warnings.warn(f"compile cache {folder}: {err}; compiling without it", stacklevel=2)
        return None
    from jax.experimental.compilation_cache import compilation_cache

    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    compilation_cache.set_cache_dir(str(folder))
    # JAX decides whether to use the cache at its first compilation: if one ran before
    # this call (in this process), make it decide again.
    compilation_cache.reset_cache()
    return folder


_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
_CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"
_compiles = [0, False]  # the count, whether the listeners are installed


def compile_count() -> int:
    """The executables XLA has compiled in this process since the first call (0 then):
    jax.monitoring's backend-compile events, less the persistent cache's hits, which
    report as compile events too. For benchmarks and for `fit_sequence`'s report."""
    if not _compiles[1]:
        import jax.monitoring

        def on_duration(name: str, _secs: float, **_kw) -> None:
            if name == _COMPILE_EVENT:
                _compiles[0] += 1

        def on_event(name: str, **_kw) -> None:
            if name == _CACHE_HIT_EVENT:
                _compiles[0] -= 1

        jax.monitoring.register_event_duration_secs_listener(on_duration)
        jax.monitoring.register_event_listener(on_event)
        _compiles[1] = True
    return _compiles[0]
