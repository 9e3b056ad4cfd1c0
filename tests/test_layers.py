"""The package's modules import one way down the layers (issue 29): core <- scenes <- drivers
<- applications. Read from the source with `ast`, so it stays that way: no import of a higher
layer, no import cycle, no function-local import of the package's own modules, and no private
name (`_x`) of another module used across modules."""

import ast
import pathlib

import pytest

PKG = pathlib.Path(__file__).resolve().parent.parent / "jisph"
LAYERS = {
    "core": ["_version", "_state", "_results", "_kernels", "_data", "_neighbors", "_operators",
             "_pressure", "_schemes", "_stages", "_step", "_reading"],
    "scenes": ["_geometry", "_scenes", "_cases", "_layout"],
    "drivers": ["_driver", "_simulate", "_ensemble", "_rollout"],
    "applications": ["_output", "_validate", "_run", "_report", "_calibrate", "_stress", "__main__",
                     "__init__"],
}
RANK = {m: i for i, ms in enumerate(LAYERS.values()) for m in ms}


def imports(path):
    """``[(module, names, top_level, line)]`` of the package-internal imports of a file."""
    tree = ast.parse(path.read_text())
    top = set(map(id, tree.body))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            if node.module:
                out.append((node.module, [a.name for a in node.names], id(node) in top,
                            node.lineno))
            else:  # from . import _x as y
                out.extend((a.name, [], id(node) in top, node.lineno) for a in node.names)
    return out


def test_every_module_has_a_layer():
    mods = {p.stem for p in PKG.glob("*.py")}
    assert mods == set(RANK), f"modules without a layer: {sorted(mods - set(RANK))}; " \
                              f"layers naming no module: {sorted(set(RANK) - mods)}"


@pytest.mark.parametrize("module", sorted(RANK))
def test_imports_go_one_way_down(module):
    bad = []
    for target, names, top, line in imports(PKG / f"{module}.py"):
        if target not in RANK:
            continue
        if RANK[target] > RANK[module]:
            bad.append(f"line {line}: {module} ({_layer(module)}) imports {target} "
                       f"({_layer(target)})")
        elif not top:
            bad.append(f"line {line}: function-local import of {target}")
        for n in names:
            if n.startswith("_") and not n.startswith("__"):
                bad.append(f"line {line}: private name {target}.{n}")
    assert not bad, "\n".join(bad)


def test_no_import_cycle():
    graph = {m: {t for t, _, _, _ in imports(PKG / f"{m}.py") if t in RANK and t != m}
             for m in RANK}
    seen, stack, cycles = set(), [], []

    def visit(m):
        if m in stack:
            cycles.append(stack[stack.index(m):] + [m])
            return
        if m in seen:
            return
        seen.add(m)
        stack.append(m)
        for t in sorted(graph[m]):
            visit(t)
        stack.pop()

    for m in sorted(graph):
        visit(m)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


# function-local imports allowed outside the package's own modules: heavy ones that most uses
# never need (matplotlib 0.5 s and its Agg backend chosen first, scipy.spatial 0.4 s), and the
# lazy jax-md partition import of `_neighbors` (its package __init__ costs ~10 s)
DEFERRED = {"_report": {"matplotlib", "matplotlib.pyplot"}, "_geometry": {"scipy.spatial"},
            "_scenes": {"scipy.spatial"},
            "_neighbors": {"importlib", "importlib.util", "sys", "jax_md"}}


@pytest.mark.parametrize("module", sorted(RANK))
def test_no_other_function_local_import(module):
    tree = ast.parse((PKG / f"{module}.py").read_text())
    top = set(map(id, tree.body))
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in top:
            if isinstance(node, ast.ImportFrom) and node.level:
                continue  # the package's own: test_imports_go_one_way_down
            name = node.names[0].name if isinstance(node, ast.Import) else node.module
            if name not in DEFERRED.get(module, ()):
                bad.append(f"line {node.lineno}: import of {name} inside a function")
    assert not bad, "\n".join(bad)


def _layer(m):
    return next(k for k, v in LAYERS.items() if m in v)
