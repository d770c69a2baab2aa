"""The layout is a contract: imports only go down the data flow, never in a circle, and
docs/ARCHITECTURE.md's map names every module of the tree."""

import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PLUGIN = os.path.join(ROOT, "plugin")

#: layers from the bottom up: a module may import its own layer (without a cycle) and those below
LAYERS = (
    ("plugin.core.errors", "plugin.core.progress", "plugin.core.version", "plugin.core.atomic", "plugin.core.arrays"),
    ("plugin.core.compiled",),
    ("plugin.core.schema", "plugin.core.options", "plugin.core.config"),
    ("plugin.core.geo",),
    ("plugin.core.io",),
    ("plugin.core.reconstruction",),
    ("plugin.core.planes",),
    ("plugin.core.adjustment",),
    ("plugin.core.correction",),
    ("plugin.core.qc",),
    ("plugin.core.precision",),
    ("plugin.core.report",),
    ("plugin.core.sim",),
    ("plugin.core",),
    ("plugin.workflow",),
    ("plugin.cli",),
    ("plugin.gui", "plugin.processing_provider"),
    ("plugin",),
)


def modules():
    """{module name: path} of every module under plugin/."""
    out = {}
    for folder, _dirs, files in os.walk(PLUGIN):
        for f in files:
            if f.endswith(".py"):
                rel = os.path.relpath(os.path.join(folder, f), ROOT)[:-3].split(os.sep)
                if rel[-1] == "__init__":
                    rel = rel[:-1]
                out[".".join(rel)] = os.path.join(folder, f)
    return out


def imports(mods):
    """{module: set of plugin modules it imports} (module level and inside functions)."""
    graph = {}
    for mod, path in mods.items():
        is_pkg = path.endswith("__init__.py")
        package = mod if is_pkg else mod.rsplit(".", 1)[0]
        deps = set()
        for node in ast.walk(ast.parse(open(path, encoding="utf-8").read())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    deps.add(sub if sub in mods else target)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
        graph[mod] = {d for d in deps if d in mods and d != mod}
    return graph


def layer(mod):
    best = None
    for rank, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if mod == p or mod.startswith(p + "."):
                if best is None or len(p) > best[1]:
                    best = (rank, len(p))
    return best[0]


def test_imports_go_down_the_layers():
    mods = modules()
    upward = [f"{m} -> {d}" for m, deps in imports(mods).items() for d in deps
              if layer(d) > layer(m) and not m.startswith(d + ".")]
    assert not upward, "imports against the data flow:\n" + "\n".join(sorted(upward))


def test_no_import_cycles():
    graph = imports(modules())
    # a package's __init__ is its face: importing a submodule runs it, so it is not an edge back
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v):   # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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
                cycles.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def map_paths(text):
    """The files of the map in docs/ARCHITECTURE.md (its first code block, a tree by indentation)."""
    block = text.split("```", 2)[1]
    stack, out = [], set()
    for line in block.splitlines():
        if not line.strip():
            continue
        indent = (len(line) - len(line.lstrip())) // 2
        entry = line.strip().split("  ")[0]      # the name(s) before the description
        first = entry.strip()
        names = [n.strip() for n in entry.split(",")]
        stack = stack[:indent]
        if first.endswith("/"):
            stack.append(first.rstrip("/"))
            continue
        for n in names:
            if n.endswith(".py"):
                out.add("/".join(stack + [n]))
    return out


def test_the_architecture_map_names_every_module():
    listed = map_paths(open(os.path.join(ROOT, "docs", "ARCHITECTURE.md"), encoding="utf-8").read())
    tree = {os.path.relpath(p, ROOT) for p in modules().values()
            if not (p.endswith("__init__.py") and os.path.getsize(p) < 200)}   # empty package markers
    assert not tree - listed, f"docs/ARCHITECTURE.md's map lacks: {sorted(tree - listed)}"
    assert not listed - tree, f"docs/ARCHITECTURE.md's map names files that are not in the tree: {sorted(listed - tree)}"
