"""`persistent_jit`: traced programs kept beside the compile cache (jaxblur/_exported.py).

The session's compile cache (tests/conftest.py) is on, so exported programs go to its
folder; each test's functions have names of their own, so their entries are theirs.
"""

import logging
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxblur import _exported
from jaxblur._exported import export_folder, persistent_jit


class Scale(eqx.Module):
    """An argument with a static field (it keys the program) and an array."""

    a: jax.Array
    power: int = eqx.field(static=True)


def _newton_sqrt(s: Scale, x, steps):
    # A loop and a static Python argument, as the fit has; `traces` counts its tracings.
    _newton_sqrt.traces += 1

    def body(_, y):
        return 0.5 * (y + x / y)

    y = jax.lax.fori_loop(0, steps, body, jnp.ones_like(x))
    return {"root": s.a * y**s.power, "steps": jnp.asarray(steps)}


def _entries(name: str) -> list:
    return sorted(export_folder().glob(f"{name}-*.jaxexport"))


@pytest.fixture
def sqrt_fn():
    _newton_sqrt.traces = 0
    for p in _entries("_newton_sqrt"):
        p.unlink()
    return _newton_sqrt


def test_a_new_process_loads_the_program_instead_of_tracing_it(sqrt_fn, caplog):
    """The first call traces and writes one entry; a fresh wrapper (a new process: nothing
    in memory) loads it without running the Python body, and gives what `eqx.filter_jit`
    gives, output structure and all. Other static arguments: another entry. An
    unreadable entry is traced again, with a warning naming it."""
    assert export_folder() is not None
    s = Scale(jnp.asarray(2.0), power=1)
    x = jnp.linspace(1.0, 9.0, 5)
    want = eqx.filter_jit(sqrt_fn)(s, x, 30)
    sqrt_fn.traces = 0

    got = persistent_jit(sqrt_fn)(s, x, 30)
    assert sqrt_fn.traces == 1 and len(_entries("_newton_sqrt")) == 1
    loaded = persistent_jit(sqrt_fn)(s, x, 30)
    assert sqrt_fn.traces == 1  # loaded, not traced
    for out in (got, loaded):
        assert jax.tree.structure(out) == jax.tree.structure(want)
        np.testing.assert_array_equal(out["root"], want["root"])
        assert int(out["steps"]) == 30
    np.testing.assert_allclose(loaded["root"], 2.0 * np.sqrt(np.asarray(x)), rtol=1e-12)

    persistent_jit(sqrt_fn)(Scale(jnp.asarray(2.0), power=2), x, 30)  # a static field
    persistent_jit(sqrt_fn)(s, x, 31)  # a static argument
    assert sqrt_fn.traces == 3 and len(_entries("_newton_sqrt")) == 3

    for p in _entries("_newton_sqrt"):
        p.write_bytes(b"not a program")
    with caplog.at_level(logging.WARNING, logger="jaxblur._exported"):
        again = persistent_jit(sqrt_fn)(s, x, 30)
    assert sqrt_fn.traces == 4
    assert "unreadable" in caplog.text and "_newton_sqrt-" in caplog.text
    np.testing.assert_array_equal(again["root"], want["root"])


def test_outputs_are_like_a_jits(sqrt_fn):
    """Loaded programs hand back uncommitted arrays (`jax.Array.committed`), as jit does:
    passed to other jitted functions, they do not key a second compilation (exported
    calls' own outputs are committed to the device)."""
    s = Scale(jnp.asarray(1.0), power=1)
    out = persistent_jit(sqrt_fn)(s, jnp.arange(1.0, 4.0), 10)
    want = jax.jit(lambda v: v + 1)(jnp.arange(1.0, 4.0))
    assert out["root"].committed == want.committed is False


def test_calls_inside_a_trace_and_without_a_cache_are_filter_jit(sqrt_fn, monkeypatch):
    """Under vmap (traced arguments) nothing is exported; with no cache folder, nothing
    is written either."""
    f = persistent_jit(sqrt_fn)
    s = Scale(jnp.asarray(1.0), power=1)
    batch = jax.vmap(lambda x: f(s, x, 20)["root"])(jnp.array([[4.0], [9.0]]))
    np.testing.assert_allclose(batch[:, 0], [2.0, 3.0], rtol=1e-12)
    assert _entries("_newton_sqrt") == []
    monkeypatch.setattr(_exported, "export_folder", lambda: None)
    np.testing.assert_allclose(f(s, jnp.array([16.0]), 20)["root"], [4.0], rtol=1e-12)
    assert _entries("_newton_sqrt") == []


def _axpy(a, x, y):
    return a * x + y


def test_inline_glue_is_one_program_on_arrays_and_the_plain_function_when_traced():
    """`inline=True` (the search's glue, `fit.select` and the pins): called on arrays, one
    exported program; traced into another program, no nested jit in its jaxpr, so the
    large programs it is traced into are what they were without the wrapper."""
    for p in _entries("_axpy"):
        p.unlink()
    glue, nested = persistent_jit(_axpy, inline=True), persistent_jit(_axpy)
    a, x, y = jnp.asarray(2.0), jnp.arange(3.0), jnp.ones(3)
    np.testing.assert_array_equal(glue(a, x, y), [1.0, 3.0, 5.0])
    assert len(_entries("_axpy")) == 1
    inner = jax.make_jaxpr(lambda *v: glue(*v))(a, x, y)
    assert not {"jit", "pjit"} & {e.primitive.name for e in inner.jaxpr.eqns}
    plain = jax.make_jaxpr(lambda *v: _axpy(*v))(a, x, y)
    assert str(inner) == str(plain)
    outer = jax.make_jaxpr(lambda *v: nested(*v))(a, x, y)
    assert [e.primitive.name for e in outer.jaxpr.eqns] in (["jit"], ["pjit"])  # by jax version


def test_entries_past_the_byte_limit_go_least_recently_used_first(tmp_path):
    for i, name in enumerate(["old", "mid", "new"]):
        p = tmp_path / f"{name}.jaxexport"
        p.write_bytes(b"x" * 100)
        t = 1_000_000 + 1000 * i
        os.utime(p, (t, t))
    _exported._evict(tmp_path, keep_bytes=250)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mid.jaxexport", "new.jaxexport"]
