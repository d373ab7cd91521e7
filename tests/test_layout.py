"""The layout holds: no import cycle among dtpipe's modules, no module-private name imported from
another module, and small functions in the rooms every change passes through (engine, cache, CLI,
registration). Read from the source with `ast`, so nothing is imported."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
ROOTS = {"dtpipe": REPO / "dtpipe", "dtpipe.stages": REPO / "stages"}
SMALL = (
    "dtpipe.engine",
    "dtpipe.cache",
    "dtpipe.cli",
    "dtpipe.stages.registration",
    "dtpipe.stages.register",
)
MAX_BODY = 60  # lines of a function's body, its signature and docstring aside


@functools.cache
def modules() -> dict[str, tuple[Path, ast.Module]]:
    """{dotted name: (file, tree)} of every module of dtpipe and its built-in stages."""
    found = {}
    for prefix, root in ROOTS.items():
        for path in sorted(root.rglob("*.py")):
            if prefix == "dtpipe" and root / "stages" in path.parents:
                continue  # an editable checkout may link dtpipe/stages to ./stages
            parts = list(path.relative_to(root).with_suffix("").parts)
            name = ".".join([prefix, *parts[:-1]] + ([] if parts[-1] == "__init__" else [parts[-1]]))
            found[name] = (path, ast.parse(path.read_text(), str(path)))
    return found


def imports(name: str, path: Path, tree: ast.Module, known: set[str]):
    """(imported module, imported name or None) for every import of a dtpipe module in `tree`,
    at any depth (an import inside a function counts too)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from ((a.name, None) for a in node.names if a.name.split(".")[0] == "dtpipe")
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            if base.split(".")[0] != "dtpipe":
                continue
            for a in node.names:
                sub = f"{base}.{a.name}"
                yield (sub, None) if sub in known else (base, a.name)


def test_no_import_cycles():
    mods = modules()
    known = set(mods)
    graph = {
        n: {m for m, _ in imports(n, p, t, known) if m in known and m != n} for n, (p, t) in mods.items()
    }
    cycles = []
    state: dict[str, int] = {}  # 1: on the path, 2: done

    def visit(n: str, path: list[str]) -> None:
        state[n] = 1
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                cycles.append(path[path.index(m) :] + [m])
            elif m not in state:
                visit(m, [*path, m])
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_no_private_name_is_imported_from_another_module():
    mods = modules()
    known = set(mods)
    found = [
        f"{n} imports {name} from {m}"
        for n, (p, t) in mods.items()
        for m, name in imports(n, p, t, known)
        if name and name.startswith("_") and not name.startswith("__")
    ]
    assert not found, "\n".join(found)


def test_functions_in_the_engine_cache_cli_and_registration_are_small():
    long = []
    for name, (path, tree) in modules().items():
        if not any(name == s or name.startswith(s + ".") for s in SMALL):
            continue
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                body = node.body
                if (
                    len(body) > 1
                    and isinstance(body[0], ast.Expr)
                    and isinstance(body[0].value, ast.Constant)
                ):
                    body = body[1:]  # the docstring
                lines = node.end_lineno - body[0].lineno + 1
                if lines > MAX_BODY:
                    long.append(f"{path.relative_to(REPO)}:{node.lineno} {node.name}: {lines} lines")
    assert not long, "\n".join(long)


def test_the_layout_is_read_from_the_source():
    mods = modules()  # the checks above see every package they name
    for package in ("dtpipe.engine", "dtpipe.cache", "dtpipe.cli", "dtpipe.stages.registration"):
        assert package in mods, package
