"""jaxhand's default persistent compilation cache (jaxhand.compile_cache): a second process
loads what the first compiled (seen as JAX's cache-hit events and log lines, never by
timing), the cache can be turned off or moved, and a cache the user configured for JAX is
left alone. Each case runs a fresh interpreter that imports jaxhand and skins the default
hand once (one small jitted program), on temporary folders, so none touches the suite's
cache or the user's."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax

ROOT = Path(__file__).resolve().parent.parent

CHILD = r"""
import json, logging
from jax import monitoring

counts = {"hits": 0, "writes": 0}
hit_modules, written_modules = [], []

def on_event(name, **kw):
    if name == "/jax/compilation_cache/cache_hits":
        counts["hits"] += 1
    elif name == "/jax/compilation_cache/cache_misses":  # recorded when an entry is written
        counts["writes"] += 1

class Lines(logging.Handler):
    def emit(self, record):
        msg = record.getMessage()
        if msg.startswith("Persistent compilation cache hit for '"):
            hit_modules.append(msg.split("'")[1])
        elif msg.startswith("Writing ") and " to persistent compilation cache" in msg:
            written_modules.append(msg.split()[1])

monitoring.register_event_listener(on_event)
for name in ("jax._src.compiler", "jax._src.compilation_cache"):
    lg = logging.getLogger(name)
    lg.setLevel(logging.DEBUG)
    lg.propagate = False
    lg.addHandler(Lines())

import sys
import jax
import numpy as np
import jaxhand
from jaxhand import compile_cache

if len(sys.argv) > 1:  # configure() after a first compile, as a CLI flag would call it
    jax.block_until_ready(jax.numpy.arange(3.0) * 2.0)
    if sys.argv[1] == "off":
        compile_cache.configure(enabled=False)
    else:
        compile_cache.configure(sys.argv[1])
# One jitted program named jit_skin (jax.jit here: it stays one program however skin is built).
jax.block_until_ready(jax.jit(jaxhand.skin)(jaxhand.default_hand(), jaxhand.base_pose()))
def tiny(x):  # a program that compiles in milliseconds
    return x * 3.0
jax.block_until_ready(jax.jit(tiny)(np.zeros(4, np.float32)))
d = compile_cache.cache_dir()
print(json.dumps({"dir": None if d is None else str(d), **counts, "hit_modules": hit_modules,
                  "written_modules": written_modules,
                  "min_compile_s": jax.config.jax_persistent_cache_min_compile_time_secs}))
"""

_JAX_VARS = ("JAX_COMPILATION_CACHE_DIR", "JAX_ENABLE_COMPILATION_CACHE", "JAXHAND_CACHE",
             "JAXHAND_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
             "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES")


def _start(tmp: Path, *args: str, **env_vars) -> subprocess.Popen:
    """Start CHILD with HOME and XDG_CACHE_HOME inside ``tmp`` (the default location is
    then ``tmp/xdg/jaxhand/jax-<version>``) and the suite's cache settings removed; ``args``
    (a folder or ``off``) make it call ``configure`` after a first compile."""
    env = {k: v for k, v in os.environ.items() if k not in _JAX_VARS}
    env.update({"HOME": str(tmp / "home"), "XDG_CACHE_HOME": str(tmp / "xdg"), **env_vars})
    return subprocess.Popen([sys.executable, "-c", CHILD, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)


def _result(p: subprocess.Popen) -> dict:
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, out + err
    return json.loads(out.strip().splitlines()[-1])


def _child(tmp: Path, *args: str, **env_vars) -> dict:
    return _result(_start(tmp, *args, **env_vars))


def _children(*starts: subprocess.Popen) -> list[dict]:
    """Independent children run side by side (the test's time is mostly their imports)."""
    return [_result(p) for p in starts]


def _entries(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file()) if folder.exists() else []


def test_a_second_process_loads_what_the_first_compiled(tmp_path):
    default = tmp_path / "xdg" / "jaxhand" / f"jax-{jax.__version__}"
    first = _child(tmp_path)
    assert first["dir"] == str(default)
    assert "jit_skin" in first["written_modules"] and first["writes"] >= 1
    assert "jit_skin" not in first["hit_modules"]
    # jaxhand's threshold keeps every program: JAX's default (1 s) would keep neither of these.
    assert first["min_compile_s"] == 0.0 and "jit_tiny" in first["written_modules"]
    files = _entries(default)
    assert files, "the first process wrote nothing to the cache folder"

    second = _child(tmp_path)
    assert second["dir"] == str(default)
    assert "jit_skin" in second["hit_modules"] and second["hits"] >= 1
    assert second["writes"] == 0 and not second["written_modules"]
    assert {p.name for p in _entries(default)} == {p.name for p in files}
    assert not (tmp_path / "home" / ".cache" / "jaxhand").exists()  # XDG_CACHE_HOME wins


def test_the_cache_can_be_turned_off(tmp_path):
    r, late = _children(_start(tmp_path, JAXHAND_CACHE="off"), _start(tmp_path / "late", "off"))
    assert r["dir"] is None
    assert r["hits"] == 0 and r["writes"] == 0 and not r["hit_modules"]
    assert not (tmp_path / "xdg" / "jaxhand").exists() and not (tmp_path / "home" / ".cache" / "jaxhand").exists()
    # configure(enabled=False) after a first compile (as a CLI flag would call it): the
    # compiles that follow are not written.
    assert late["dir"] is None and "jit_skin" not in late["written_modules"]
    assert not any(p.name.startswith("jit_skin") for p in _entries(tmp_path / "late"))


def test_the_cache_can_be_moved(tmp_path):
    moved = tmp_path / "moved cache"
    later = tmp_path / "b" / "later"  # configure(folder) after a first compile
    r, late, home = _children(_start(tmp_path, JAXHAND_CACHE_DIR=str(moved)), _start(tmp_path / "b", str(later)),
                              _start(tmp_path / "h", XDG_CACHE_HOME=""))  # without XDG_CACHE_HOME: ~/.cache
    assert r["dir"] == str(moved) and "jit_skin" in r["written_modules"]
    assert any(p.name.startswith("jit_skin") for p in _entries(moved))
    assert not (tmp_path / "xdg" / "jaxhand").exists()
    assert late["dir"] == str(later) and any(p.name.startswith("jit_skin") for p in _entries(later))
    assert home["dir"] == str(tmp_path / "h" / "home" / ".cache" / "jaxhand" / f"jax-{jax.__version__}")


def test_jax_settings_of_the_user_are_left_alone(tmp_path):
    own = tmp_path / "jax's own"
    r, off = _children(_start(tmp_path, JAX_COMPILATION_CACHE_DIR=str(own), JAXHAND_CACHE_DIR=str(tmp_path / "no")),
                       _start(tmp_path / "b", JAX_ENABLE_COMPILATION_CACHE="false"))
    assert r["dir"] == str(own)
    assert r["min_compile_s"] == 1.0  # JAX's default threshold, not jaxhand's
    assert not (tmp_path / "no").exists() and not (tmp_path / "xdg" / "jaxhand").exists()
    assert off["dir"] is None and off["writes"] == 0 and not (tmp_path / "b" / "xdg" / "jaxhand").exists()
