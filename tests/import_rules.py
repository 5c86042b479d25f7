"""The layout's import rules (LAYOUT.md), checked on the import graph of the source tree.

Every ``import`` and ``from ... import`` counts, the lazy ones inside functions too: a lazy
import still runs, so it still ties the two modules together. ``problems(sources)`` takes
``{module name: source text}``, so a test can check the real tree and breached copies of it.
"""

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("jaxclip", "prior", "policy_bridge", "experiments")

# The modules at jaxclip's root, below every subpackage; ``jaxclip/__init__.py`` (the version
# and the PRNG switch) is one of them.
JAXCLIP_ROOT = (
    "jaxclip",
    "jaxclip.errors",
    "jaxclip.runlock",
    "jaxclip.threefry_cpu",
    "jaxclip.fileio",
    "jaxclip.memory",
    "jaxclip.progress",
    "jaxclip.crash_hook",
)
# Floors of groups, lowest first; a group is a package and everything under it. Groups on one
# floor never import each other.
FLOORS = (
    ("jaxclip root",),
    ("jaxclip.nn", "jaxclip.data", "jaxclip.parallel"),
    ("jaxclip.train",),
    ("jaxclip.clip",),
    ("prior", "policy_bridge"),
    ("experiments",),
)
# Inside experiments: the same, one floor above another; its root modules are its floor 0.
EXPERIMENTS_ROOT = ("experiments", "experiments.synthetic_video", "experiments.bundle")
EXPERIMENTS_FLOORS = (
    ("experiments root",),
    ("experiments.sweep",),
    ("experiments.bench", "experiments.demo"),
    ("experiments.cli",),
    ("experiments.main",),
)
# The prior shares the training engine with the AV-CLIP, never the AV-CLIP's own code.
PRIOR_APART_FROM = "jaxclip.clip"
# Where argparse and torch may be imported; torch only lazily (inside a function) in jaxclip.
ARGPARSE_HOME = "experiments.cli"
TORCH_HOME = "policy_bridge"
LAZY_TORCH_READERS = ("jaxclip.data.arrays", "jaxclip.fileio")
TORCH_MODULES = ("torch", "transformers")
# The libraries name a setting by its field (``jaxclip.errors.field``); only the command line
# knows its flag. Docstrings may still say which flag sets what.
FIELD_NAMING = ("jaxclip", "prior", "policy_bridge")
FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")
# A command as typed: the command line renders a library's ``errors.command`` marker so.
COMMAND = re.compile(r"steve-audio [a-z][a-z-]*")


def tree_sources(root: Path = ROOT) -> dict[str, str]:
    sources = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            sources[".".join(parts)] = path.read_text()
    return sources


def imports_of(source: str, modules) -> list[tuple[str, int, bool]]:
    """``(imported module, line, lazy)`` for each import in ``source``. ``from a import b``
    names module ``a.b`` when that is one of ``modules``, else ``a``."""
    found = []

    def visit(node, lazy: bool):
        for child in ast.iter_child_nodes(node):
            inner = lazy or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
            if isinstance(child, ast.Import):
                found.extend((alias.name, child.lineno, lazy) for alias in child.names)
            elif isinstance(child, ast.ImportFrom) and child.module and not child.level:
                for alias in child.names:
                    name = f"{child.module}.{alias.name}"
                    found.append((name if name in modules else child.module, child.lineno, lazy))
            visit(child, inner)

    visit(ast.parse(source), False)
    return list(dict.fromkeys(found))


def group_of(module: str, root=JAXCLIP_ROOT, floors=FLOORS) -> tuple[int, str] | None:
    """``(floor, group)`` of one of the project's modules; None for anything outside it.
    ``root``: the modules of floor 0's first group, named by ``floors[0][0]``."""
    if module in root:
        return 0, floors[0][0]
    for floor, groups in enumerate(floors):
        for group in groups:
            if module == group or module.startswith(group + "."):
                return floor, group
    return None


def experiments_group_of(module: str) -> tuple[int, str] | None:
    """``(floor, group)`` inside experiments; None for a module outside it."""
    return group_of(module, EXPERIMENTS_ROOT, EXPERIMENTS_FLOORS)


def import_graph(sources: dict[str, str]) -> dict[str, set[str]]:
    return {
        module: {name for name, _, _ in imports_of(text, sources) if name in sources}
        for module, text in sources.items()
    }


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module, or a module importing itself
    (Tarjan's algorithm)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def connect(node):
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for other in sorted(graph[node]):
            if other not in index:
                connect(other)
                low[node] = min(low[node], low[other])
            elif other in on_stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1 or node in graph[node]:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            connect(node)
    return found


def problems(sources: dict[str, str]) -> list[str]:
    """Every breach of the rules, one line each; empty when the tree keeps them."""
    found = []
    for module, text in sorted(sources.items()):
        here = group_of(module)
        for name, line, lazy in imports_of(text, sources):
            where = f"{module}:{line}"
            top = name.split(".")[0]
            if top == "argparse" and not _inside(module, ARGPARSE_HOME):
                found.append(f"{where}: argparse outside {ARGPARSE_HOME}")
            if top in TORCH_MODULES and not _inside(module, TORCH_HOME):
                if module not in LAZY_TORCH_READERS:
                    found.append(f"{where}: {top} outside {TORCH_HOME}")
                elif not lazy:
                    found.append(f"{where}: {top} imported at module level, not lazily")
            if _inside(module, "prior") and _inside(name, PRIOR_APART_FROM):
                found.append(f"{where}: prior imports {name}; it shares jaxclip.train only")
            inner = experiments_group_of(module), experiments_group_of(name)
            found += _floor_problems(where, *inner, name)
            there = group_of(name)
            if here is None or there is None or here[1] == there[1]:
                continue
            if here[1] == "jaxclip.nn":
                found.append(f"{where}: jaxclip.nn imports {name}; it uses only jax and numpy")
            else:
                found += _floor_problems(where, here, there, name)
        if any(_inside(module, package) for package in FIELD_NAMING):
            found += [f"{module}:{line}: names the flag {flag}" for flag, line in flags_in(text)]
    found += [f"circle: {' -> '.join(component)}" for component in circles(import_graph(sources))]
    return found


def flags_in(source: str) -> list[tuple[str, int]]:
    """``(flag, line)`` for each CLI flag (or typed command) that a string literal of
    ``source`` names, docstrings aside."""
    tree = ast.parse(source)
    docstrings = {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
        and node.body
        and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }
    return [
        (flag, node.lineno)
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant) and isinstance(node.value, str)
        if id(node) not in docstrings
        for flag in FLAG.findall(node.value) + COMMAND.findall(node.value)
    ]


def package_arrows(sources: dict[str, str]) -> set[tuple[str, str]]:
    """The top-level packages that import one another, as ``(importer, imported)``."""
    graph = import_graph(sources)
    return {
        (module.split(".")[0], name.split(".")[0])
        for module, names in graph.items()
        for name in names
        if module.split(".")[0] != name.split(".")[0]
    }


def _floor_problems(where: str, here, there, name: str) -> list[str]:
    """An import from group ``here`` of group ``there`` (each ``(floor, group)`` or None):
    upward, or between two groups of one floor, is a breach."""
    if here is None or there is None or here[1] == there[1]:
        return []
    if there[0] > here[0]:
        return [f"{where}: imports {name}, which is upward"]
    if there[0] == here[0]:
        return [f"{where}: imports {name}; {here[1]} and {there[1]} are independent"]
    return []


def _inside(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")
