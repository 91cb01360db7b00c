"""Every import points down: the layer order of the folder tree, checked on the source with `ast`.

  0  fpjax.base    shared tools, formats and the model's spec, numpy only (cli, geometry, curve, model_spec,
                   depth preprocessing, shards)
  1  fpjax         the model library (JAX)
  2  envs          the simulator, expert and data generation
  3  train.rosbag, train.data    reading the data
  4  train         training and evaluation
  5  export        the onboard side: JAX-free again, so it sees only export and fpjax.base

A module may import its own layer or any lower one, never a higher one, and modules never import each
other in a cycle. Imports inside functions count too (a lazy import is still a dependency). fpjax.base
and export import no JAX at all; export imports nothing else of ours (the model's configs, constants
and parameter shapes are fpjax.base.model_spec), unless a function-local import is listed in
EXPORT_EXCEPTIONS with its reason.
"""

from __future__ import annotations

import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("fpjax", "envs", "train", "export")
# Longest matching prefix wins.
LAYERS = {"fpjax.base": 0, "fpjax": 1, "envs": 2, "train.rosbag": 3, "train.data": 3, "train": 4, "export": 5}
JAX_FREE = ("fpjax.base", "export")
# (importer, imported) -> why export may import it, inside a function only (none needed today).
EXPORT_EXCEPTIONS: dict[tuple[str, str], str] = {}


def _module_name(path: str) -> str:
    rel = os.path.relpath(path, ROOT)[: -len(".py")].split(os.sep)
    return ".".join(rel[:-1] if rel[-1] == "__init__" else rel)


def _all_modules() -> dict[str, str]:
    out = {}
    for pkg in PACKAGES:
        for dirpath, _, files in os.walk(os.path.join(ROOT, pkg)):
            for f in files:
                if f.endswith(".py"):
                    path = os.path.join(dirpath, f)
                    out[_module_name(path)] = path
    return out


MODULES = _all_modules()


def _is_package(name: str) -> bool:
    return os.path.isfile(os.path.join(ROOT, *name.split("."), "__init__.py"))


def _imports(name: str, path: str) -> list[tuple[str, int, bool]]:
    """(imported module, line, inside a function) for every import statement of the module."""
    tree = ast.parse(open(path).read(), path)
    out = []

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            local = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                out.extend((a.name, child.lineno, in_function) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:  # relative: resolve against this module's package
                    pkg = name if _is_package(name) else name.rpartition(".")[0]
                    pkg = ".".join(pkg.split(".")[: len(pkg.split(".")) - child.level + 1])
                    base = f"{pkg}.{base}" if base else pkg
                for a in child.names:  # `from pkg import mod` depends on pkg.mod
                    sub = f"{base}.{a.name}"
                    out.append((sub if sub in MODULES else base, child.lineno, in_function))
            visit(child, local)

    visit(tree, False)
    return out


IMPORTS = {name: _imports(name, path) for name, path in MODULES.items()}


def _layer(name: str) -> int | None:
    keys = [k for k in LAYERS if name == k or name.startswith(k + ".")]
    return LAYERS[max(keys, key=len)] if keys else None


def _ours(name: str) -> bool:
    return name.partition(".")[0] in PACKAGES


def test_every_module_is_in_a_layer():
    assert all(_layer(m) is not None for m in MODULES)
    assert {"fpjax.base.cli", "envs.depth", "train.loop", "export.runtime"} <= set(MODULES)


def test_no_upward_import():
    bad = [
        f"{name} (layer {_layer(name)}) imports {dep} (layer {_layer(dep)}) at line {line}"
        for name, deps in IMPORTS.items()
        for dep, line, _ in deps
        if _ours(dep) and _layer(dep) > _layer(name)
    ]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("layer", JAX_FREE)
def test_jax_free_layers_import_no_jax(layer):
    bad = [
        f"{name} imports {dep} at line {line}"
        for name, deps in IMPORTS.items()
        if name == layer or name.startswith(layer + ".")
        for dep, line, _ in deps
        if dep.partition(".")[0] in ("jax", "jaxlib")
    ]
    assert not bad, "\n".join(bad)


def test_export_sees_only_export_and_fpjax_base():
    bad = []
    for name, deps in IMPORTS.items():
        if not name.startswith("export"):
            continue
        for dep, line, in_function in deps:
            if not _ours(dep) or _layer(dep) in (0, 5) or dep == "fpjax":
                continue
            if in_function and (name, dep) in EXPORT_EXCEPTIONS:
                continue
            bad.append(f"{name} imports {dep} at line {line}{'' if in_function else ' (module level)'}")
    assert not bad, "\n".join(bad)


def test_no_import_cycle():
    graph = {
        name: sorted({d for d, _, _ in deps if d in MODULES and d != name}) for name, deps in IMPORTS.items()
    }
    cycles, done = [], set()

    def walk(node, stack):  # depth-first; a node already on the stack closes a cycle
        if node in stack:
            cycles.append(stack[stack.index(node) :] + [node])
            return
        if node in done:
            return
        for dep in graph[node]:
            walk(dep, stack + [node])
        done.add(node)

    for name in sorted(graph):
        walk(name, [])
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)
