"""The layout rules of the package (DESIGN.md, "Layout"): no import circle among jaxhand's
modules (imports inside function bodies count: they are where circles hide), every module
imports on its own in a fresh interpreter, modules and functions stay small, and no module,
benchmark or notebook reaches into another module's private names."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "jaxhand"
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {_module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _resolve(importer: str, level: int, module: str | None) -> str:
    if level == 0:
        return module or ""
    base = importer.split(".")
    if not _is_package(importer):
        base = base[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([module] if module else []))


def _imports(name: str):
    """(target module, imported names) of every import statement in module ``name``."""
    tree = ast.parse(MODULES[name].read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, ()
        elif isinstance(node, ast.ImportFrom):
            yield _resolve(name, node.level, node.module), tuple(a.name for a in node.names)


def _edges(name: str) -> set[str]:
    """The jaxhand modules that importing ``name`` runs: each imported module, the
    submodules named in ``from package import submodule``, and the packages above a target
    that are not ``name``'s own (its own packages are already importing)."""
    out = set()
    own = {".".join(name.split(".")[:k]) for k in range(1, name.count(".") + 1)}
    for target, names in _imports(name):
        if not target.startswith("jaxhand"):
            continue
        found = [f"{target}.{n}" for n in names if f"{target}.{n}" in MODULES]
        if target in MODULES and (len(found) < len(names) or not names):
            found.append(target)
        for t in found:
            parts = t.split(".")
            for k in range(1, len(parts) + 1):
                mod = ".".join(parts[:k])
                if mod in MODULES and mod not in own and mod != name:
                    out.add(mod)
    return out


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_cycle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circle():
    graph = {m: _edges(m) for m in MODULES}
    circles = _cycles(graph)
    assert not circles, "import circles among jaxhand modules: " + "; ".join(" <-> ".join(c) for c in circles)


def test_every_module_imports_alone_in_a_fresh_interpreter():
    code = (
        "import importlib, sys, traceback\n"
        f"names = {sorted(MODULES)!r}\n"
        "bad = []\n"
        "for n in names:\n"
        "    for k in [k for k in sys.modules if k == 'jaxhand' or k.startswith('jaxhand.')]:\n"
        "        del sys.modules[k]\n"
        "    try:\n"
        "        importlib.import_module(n)\n"
        "    except Exception:\n"
        "        bad.append(n + ': ' + traceback.format_exc(limit=2))\n"
        "print('\\n'.join(bad))\n"
        "sys.exit(1 if bad else 0)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_command_lines_start_without_the_solvers_or_the_mesh_library():
    """Importing optimistix and lineax takes 0.3-0.5 s, trimesh (with scipy.spatial) more;
    a process whose solves are stored programs never traces them, so the command lines
    import them when a solve is traced or a mesh written, not at start."""
    code = ("import sys, jaxhand, jaxhand.fit.__main__, jaxhand.sweep.cli, jaxhand.sim\n"
            "print(sorted(m for m in ('optimistix', 'lineax', 'trimesh') if m in sys.modules))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[]", r.stdout


def test_modules_and_functions_are_small():
    long_modules, long_functions = [], []
    for name, path in MODULES.items():
        text = path.read_text()
        n = text.count("\n")
        if n > MAX_MODULE_LINES:
            long_modules.append(f"{name} ({n} lines)")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    long_functions.append(f"{name}.{node.name} ({length} lines)")
    assert not (long_modules or long_functions), (f"modules over {MAX_MODULE_LINES} lines: {long_modules}; "
                                                  f"functions over {MAX_FUNCTION_LINES} lines: {long_functions}")


def _private_uses(tree: ast.AST, where: str, importer: str | None) -> list[str]:
    """``from jaxhand.x import _name`` and ``alias._name`` on an imported jaxhand module."""
    aliases, bad = {}, []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            target = _resolve(importer, node.level, node.module) if importer else (node.module or "")
            if not target.startswith("jaxhand"):
                continue
            for a in node.names:
                full = f"{target}.{a.name}"
                if full in MODULES:
                    aliases[a.asname or a.name] = full
                elif a.name.startswith("_") and not a.name.startswith("__") and target != importer:
                    bad.append(f"{where}: from {target} import {a.name}")
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("jaxhand"):
                    aliases[a.asname or a.name.split(".")[0]] = a.name if a.asname else "jaxhand"
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                and node.attr.startswith("_") and not node.attr.startswith("__")):
            bad.append(f"{where}: {node.value.id}.{node.attr}")
    return bad


def test_no_private_names_across_modules():
    bad = []
    for name, path in MODULES.items():
        bad += _private_uses(ast.parse(path.read_text()), name, name)
    for path in sorted((ROOT / "benchmarks").glob("*.py")):
        bad += _private_uses(ast.parse(path.read_text()), str(path.relative_to(ROOT)), None)
    for path in sorted((ROOT / "notebooks").glob("*.ipynb")):
        cells = json.loads(path.read_text())["cells"]
        src = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
        src = "\n".join(line for line in src.splitlines() if not line.lstrip().startswith(("%", "!")))
        bad += _private_uses(ast.parse(src), str(path.relative_to(ROOT)), None)
    assert not bad, "private names used across modules:\n" + "\n".join(bad)
