"""Jitted functions whose traced programs are kept on disk beside the compile cache.

JAX's persistent compilation cache saves XLA's work, but every new process still traces
and lowers each program before it can look it up: a 3-dot fit whose executables all come
from the cache spent 7.5 s tracing (6 s of it in the LM stage and the bound) and 3.3 s
lowering, of 19 s (docs/results.md, "Traced programs kept beside the cache").
`persistent_jit` keeps the lowered program too (`jax.export`, serialised), keyed by the
call's static arguments and array shapes and by jaxblur's source and the numerical
packages' versions, so a later process loads the program, and XLA's cache its executable.

Without a compile cache folder (`jaxblur.enable_compile_cache`, or JAX's own
``JAX_COMPILATION_CACHE_DIR``), and for calls inside another trace (vmap, jit), a
`persistent_jit` function is `eqx.filter_jit` of it. The entries are pickles beside
JAX's own: the folder is trusted code, as JAX says of its cache.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import io
import logging
import os
import pickle
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

_log = logging.getLogger(__name__)

# The exported programs keep at most this many bytes (least recently used go first); a
# canonical capture's fit leaves 0.7 MB of them.
EXPORT_MAX_BYTES = 2**28
_FOLDER = "jaxblur-exported"
_TRACING_FLAGS = (
    "jax_enable_x64",
    "jax_default_matmul_precision",
    "jax_numpy_dtype_promotion",
    "jax_numpy_rank_promotion",
    "jax_default_prng_impl",
)
_PACKAGES = ("jax", "jaxlib", "equinox", "optimistix", "lineax", "jaxopt", "numpy")


@functools.cache
def _code_version() -> str:
    """A digest of jaxblur's sources and the versions of the packages that trace it: a
    program exported by other code is never loaded."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parent
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    for name in _PACKAGES:
        try:
            h.update(f"{name}={importlib.metadata.version(name)}".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{name}=none".encode())
    return h.hexdigest()


def export_folder() -> Path | None:
    """Where exported programs go: beside the compile cache in use, or None (no cache, or
    one JAX reaches by URL, such as gs://, which is not a local folder)."""
    base = jax.config.jax_compilation_cache_dir
    if not base or "://" in str(base):
        return None
    return Path(base) / _FOLDER


class _Leaf:
    """An array's place in a pickled output skeleton."""


def _is_traced(leaves) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in leaves)


def _run(entry, leaves):
    """Call an exported program. Its outputs come committed to the device, unlike a jit's:
    passed on, they would key every later jitted function apart from the same arrays
    made elsewhere (a second compilation each), so they are given back uncommitted."""
    call, out_tree = entry
    return jax.tree.unflatten(out_tree, [jnp.asarray(np.asarray(x)) for x in call(*leaves)])


def _pickled(obj) -> bytes:
    """`obj` pickled without the memo, so that equal objects give the same bytes whether
    or not they share parts."""
    buf = io.BytesIO()
    p = pickle.Pickler(buf, protocol=4)
    p.fast = True
    p.dump(obj)
    return buf.getvalue()


def _write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _evict(folder: Path, keep_bytes: int) -> None:
    """Drop the least recently used entries until the folder holds ≤ keep_bytes."""
    entries = []
    for p in folder.glob("*.jaxexport"):
        try:
            st = p.stat()
        except OSError:
            continue
        entries.append((st.st_mtime, st.st_size, p))
    total = sum(size for _, size, _ in entries)
    for _, size, p in sorted(entries):
        if total <= keep_bytes:
            break
        p.unlink(missing_ok=True)
        total -= size


class persistent_jit:  # noqa: N801 (used as a decorator, like eqx.filter_jit)
    """`eqx.filter_jit(fun)` whose traced program is also kept on disk when a compile
    cache is on (module docstring): arrays are traced, every other argument is static and,
    with the shapes, keys the program. `jitted`: the plain `eqx.filter_jit` (for `lower`,
    and what runs without a cache).

    `inline`: inside another trace, call `fun` itself rather than a nested jit (for the
    search's small glue: on concrete arrays one program, inside a trace the plain
    function, so the program that traces it is what it was without the wrapper)."""

    def __init__(self, fun: Callable, *, inline: bool = False):
        functools.update_wrapper(self, fun)
        self.fun = fun
        self.inline = inline
        self.jitted = eqx.filter_jit(fun)
        self._loaded: dict[Any, tuple[Callable, Any]] = {}
        self._lock = threading.Lock()

    def lower(self, *args, **kwargs):
        return self.jitted.lower(*args, **kwargs)

    def __call__(self, *args, **kwargs):
        dynamic, static = eqx.partition((args, kwargs), eqx.is_array)
        leaves, in_tree = jax.tree.flatten(dynamic)
        if _is_traced(leaves):
            return (self.fun if self.inline else self.jitted)(*args, **kwargs)
        folder = export_folder()
        if folder is None:
            return self.jitted(*args, **kwargs)
        avals = tuple((x.shape, str(x.dtype), bool(getattr(x, "weak_type", False))) for x in leaves)
        # Static arguments compare by equality, as `eqx.filter_jit`'s do.
        static_leaves, static_tree = jax.tree.flatten(static)
        key = (in_tree, avals, static_tree, tuple(static_leaves))
        try:
            entry = self._loaded.get(key)
        except TypeError:  # an unhashable static argument: filter_jit says so
            return self.jitted(*args, **kwargs)
        if entry is None:
            with self._lock:
                entry = self._loaded.get(key)
                if entry is None:
                    entry = self._load_or_export(folder, key, static, leaves)
                    if entry is False:
                        self._loaded[key] = entry
                        return self.jitted(*args, **kwargs)
                    # The first call compiles (or loads from XLA's cache) under the lock:
                    # the search's other thread (both views fit at once) waits for it.
                    out = _run(entry, leaves)
                    self._loaded[key] = entry
                    return out
        if entry is False:
            return self.jitted(*args, **kwargs)
        return _run(entry, leaves)

    def _load_or_export(self, folder, key, static, leaves):
        in_tree = key[0]
        try:
            static_bytes = _pickled(static)
        except Exception:  # a static argument that does not pickle: no disk entry
            return False
        digest = hashlib.sha256(
            b"|".join(
                [
                    self.fun.__module__.encode(),
                    self.fun.__qualname__.encode(),
                    repr(key[:2]).encode(),
                    static_bytes,
                    _code_version().encode(),
                    jax.default_backend().encode(),
                    # The settings that change what tracing makes of the same code.
                    repr([getattr(jax.config, name) for name in _TRACING_FLAGS]).encode(),
                ]
            )
        ).hexdigest()[:32]
        path = folder / f"{self.fun.__qualname__}-{digest}.jaxexport"
        if path.exists():
            try:
                exported, skeleton = pickle.loads(path.read_bytes())
                exp = jax.export.deserialize(bytearray(exported))
                out_tree = jax.tree.structure(skeleton)
                os.utime(path)  # least recently used goes first (`_evict`)
                return jax.jit(exp.call), out_tree
            except Exception as err:  # an unreadable entry: export it again
                _log.warning("exported program %s unreadable (%s): tracing again", path, err)
                path.unlink(missing_ok=True)
        outs = []

        def flat(*xs):
            args, kwargs = eqx.combine(jax.tree.unflatten(in_tree, xs), static)
            outs.append(self.fun(*args, **kwargs))
            return jax.tree.leaves(outs[-1])

        specs = [
            jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=getattr(x, "weak_type", False))
            for x in leaves
        ]
        try:
            exp = jax.export.export(jax.jit(flat))(*specs)
            # The output's structure as an object with placeholders for its arrays: a
            # pickled treedef does not survive (equinox's flatten keeps a sentinel that
            # it compares by identity).
            skeleton = jax.tree.map(lambda _: _Leaf(), outs[-1])
            out_tree = jax.tree.structure(skeleton)
            serialised = bytes(exp.serialize())
            # Run what a later process loads: a deserialised program's outputs are never
            # weakly typed, and their types key the programs they are passed to.
            exp = jax.export.deserialize(bytearray(serialised))
            buf = io.BytesIO()
            pickle.dump((serialised, skeleton), buf, protocol=4)
        except Exception as err:
            # Not exportable (a host callback, a non-array output) or not serialisable:
            # this call's program runs as plain jit; a genuine error raises there.
            _log.debug("%s not exported: %s", self.fun.__qualname__, err)
            return False
        try:
            _write_atomic(path, buf.getvalue())
            _evict(folder, EXPORT_MAX_BYTES)
        except OSError as err:
            _log.warning("exported program %s not written: %s", path, err)
        return jax.jit(exp.call), out_tree
