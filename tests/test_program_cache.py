"""Traced programs kept on disk (jaxhand.program_cache): a second process loads what the
first exported instead of tracing it, with the same result; the store is off with the
compilation cache or on its own switch; inside a trace (vmap), for outputs that are not
arrays, or for static fields without a stable digest, a cached function is the plain jit."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxhand import program_cache
from jaxhand.hand.model import StaticArray
from jaxhand.program_cache import cached_jit

ROOT = Path(__file__).resolve().parent.parent

CHILD = r"""
import hashlib
import json
import numpy as np
import jaxhand
from jaxhand import program_cache
from jaxhand.fit.api import hand_centre
from jaxhand.tracing import trace_count
trace_count("hand_centre")  # start listening
c = hand_centre(jaxhand.default_hand(), jaxhand.named_pose("fist"))
d = program_cache.programs_dir()
print(json.dumps({"centre": np.asarray(c).tolist(), "stats": program_cache.stats(),
                  "traced": trace_count("hand_centre"), "dir": None if d is None else str(d)}))
"""


def _child(cache: Path, **env_vars) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION", "JAXHAND_"))}
    env.update({"JAXHAND_CACHE_DIR": str(cache), **env_vars})
    p = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, cwd=ROOT, env=env,
                       timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_a_second_process_loads_the_traced_program(tmp_path):
    first = _child(tmp_path)
    assert first["dir"] == str(tmp_path / "programs")
    assert first["stats"]["exported"] == 1 and first["stats"]["loaded"] == 0
    assert list((tmp_path / "programs").glob("hand_centre-*.jaxexport"))
    second = _child(tmp_path)
    assert second["stats"] == {"loaded": 1, "exported": 0, "plain": 0}
    assert second["traced"] == 0  # hand_centre itself was not traced again
    np.testing.assert_array_equal(second["centre"], first["centre"])


def test_the_store_is_off_with_the_cache_or_on_its_own(tmp_path):
    for name, env in (("no cache", {"JAXHAND_CACHE": "off"}), ("no programs", {"JAXHAND_PROGRAMS": "off"})):
        r = _child(tmp_path / name, **env)
        assert r["dir"] is None and r["stats"]["exported"] == 0 and r["stats"]["plain"] == 1
        assert not (tmp_path / name / "programs").exists()


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.setattr(program_cache, "programs_dir", lambda: tmp_path)
    return tmp_path


def test_traced_calls_and_unstorable_outputs_use_the_plain_jit(store):
    @cached_jit(static_argnames=("n",))
    def power(x, n):
        return (x ** n, [x.sum()])

    before = program_cache.stats()
    x = jnp.arange(4.0)
    out = power(x, n=3)
    assert program_cache.stats()["exported"] == before["exported"] + 1
    np.testing.assert_allclose(out[0], np.arange(4.0) ** 3)
    assert isinstance(out, tuple) and isinstance(out[1], list)
    # Under vmap the arguments are tracers: the plain jit, batched as any jitted function.
    np.testing.assert_allclose(jax.vmap(lambda r: power(r, 2)[0])(jnp.ones((2, 4)) * 2.0), 4.0)
    # A signature already exported in this process runs its program again.
    np.testing.assert_allclose(power(x + 1.0, n=3)[0], (np.arange(4.0) + 1) ** 3)
    assert program_cache.stats()["exported"] == before["exported"] + 1

    @cached_jit
    def as_dict(x):
        return {"twice": 2 * x}

    plain = program_cache.stats()["plain"]
    assert float(as_dict(jnp.float32(2.0))["twice"]) == 4.0  # a dict output: not stored
    assert program_cache.stats()["plain"] == plain + 1
    assert not list(store.glob("as_dict-*"))


def test_outputs_are_committed_as_the_plain_jits(store):
    """A stored program's outputs are uncommitted when its arguments were (as the plain
    jit's), so a jitted function that gets them next is not traced a second time for
    committed arguments; a committed argument gives committed outputs."""
    @cached_jit
    def double(x):
        return (2.0 * x,)

    traces = []

    @jax.jit
    def after(y):
        traces.append(1)
        return y + 1.0

    x = jnp.arange(3.0)
    assert not x.committed
    first = after(x)
    via_store = double(x)[0]
    assert via_store.committed == jax.jit(double.jitted)(x)[0].committed
    np.testing.assert_allclose(after(via_store), first + 2.0 * np.arange(3.0) - np.arange(3.0))
    assert len(traces) == 1  # the stored program's output is the same signature to `after`
    pinned = jax.device_put(x, jax.devices()[0])
    assert pinned.committed and double(pinned)[0].committed


def _treedef_digest(tree) -> str:
    h = hashlib.sha256()
    program_cache._digest_treedef(jax.tree.structure(tree), h)
    return h.hexdigest()


class _Holder(eqx.Module):
    x: jax.Array
    k: float = eqx.field(static=True)
    table: StaticArray = eqx.field(static=True)


def test_the_digest_tells_static_fields_apart_and_not_array_values():
    x, t = jnp.zeros(3), StaticArray(np.arange(3))
    base = _treedef_digest(_Holder(x, 1.0, t))
    assert _treedef_digest(_Holder(jnp.ones(3), 1.0, StaticArray(np.arange(3)))) == base  # arrays are inputs
    assert _treedef_digest(_Holder(x, 2.0, t)) != base
    assert _treedef_digest(_Holder(x, 1.0, StaticArray(np.arange(3) + 1))) != base
    assert program_cache._hexdigest(np.arange(3)) != program_cache._hexdigest(np.arange(3.0))
    with pytest.raises(program_cache._Unstable):
        program_cache._hexdigest(lambda: 0)
