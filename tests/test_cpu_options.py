"""XLA CPU options per program family (jaxhand.cpu_options): given where the CPU backend
accepts them, left out where it does not or where the user turns them off; a function
compiled with them eagerly is also callable inside another program (inlined plainly, as JAX
allows compiler options on a top-level jit only), with the same values; so is a stored
program (cached_jit), which is kept in the store with its options."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxhand import program_cache
from jaxhand.cpu_options import FITTER_OPTIONS, jit_kwargs, top_level_jit
from jaxhand.program_cache import cached_jit
from jaxhand.tracing import any_traced


def _f(x, k):
    return jnp.cumsum(jnp.sin(x) * k)


def test_options_are_given_on_the_cpu_and_refused_ones_are_left_out(monkeypatch):
    assert jax.default_backend() == "cpu"
    assert jit_kwargs(FITTER_OPTIONS) == {"compiler_options": FITTER_OPTIONS}
    assert jit_kwargs({"xla_cpu_no_such_option_anywhere": True}) == {}
    monkeypatch.setenv("JAXHAND_CPU_OPTIONS", "off")
    assert jit_kwargs(FITTER_OPTIONS) == {}
    monkeypatch.delenv("JAXHAND_CPU_OPTIONS")
    assert not any_traced((np.ones(2), "a"), {"k": 3})
    seen = []
    jax.jit(lambda x: seen.append(any_traced((x,), {})) or x)(jnp.ones(2))
    assert seen == [True]


def test_top_level_jit_eager_and_inside_other_programs():
    f = top_level_jit(_f, static_argnames=("k",))
    x = jnp.linspace(0.0, 1.0, 7)
    want = np.cumsum(np.sin(np.linspace(0.0, 1.0, 7)) * 3)
    np.testing.assert_allclose(np.asarray(f(x, k=3)), want, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(jax.jit(lambda y: f(y, k=3) + 1.0)(x)), want + 1.0, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda y: f(y, k=3))(jnp.stack([x, x]))), [want, want], rtol=1e-5)
    assert f.lower(x, k=3).compile() is not None


def test_a_stored_program_with_options_inside_other_programs():
    g = cached_jit(_f, static_argnames=("k",), cpu_options=FITTER_OPTIONS)
    x = jnp.linspace(0.0, 1.0, 5)
    before = program_cache.stats()
    eager = np.asarray(g(x, k=2))
    after = program_cache.stats()  # kept in the store (exported, or loaded from an earlier run), not run plainly
    assert after["loaded"] + after["exported"] == before["loaded"] + before["exported"] + 1
    assert after["plain"] == before["plain"]
    np.testing.assert_allclose(eager, np.cumsum(np.sin(np.linspace(0.0, 1.0, 5)) * 2), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(jax.jit(lambda y: g(y, k=2))(x)), eager, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.grad(lambda y: g(y, k=2)[-1])(x)), 2 * np.cos(np.asarray(x)),
                               rtol=1e-5)
