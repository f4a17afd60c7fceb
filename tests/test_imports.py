"""The import rules of the README and of each sub-package's docstring, read from the source
(module-level and function-level imports alike), and the size rule of functions: a change that
breaks the architecture fails here instead of being found by the next engineer."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# room -> rooms it must not import (a room is a package, or a sub-package of adapt)
FORBIDDEN = {
    "scenarios": {"adapt", "memory", "detector"},
    "memory": {"adapt", "detector"},
    "detector": {"adapt", "memory"},
    "adapt.novelty": {"adapt.job", "adapt.agent", "adapt.study", "adapt.cli", "memory"},
    "adapt.job": {"adapt.agent", "adapt.study", "adapt.cli"},
    "adapt.agent": {"adapt.study", "adapt.cli"},
    "adapt.study": {"adapt.cli"},
    "adapt.config": {"adapt.novelty", "adapt.job", "adapt.agent", "adapt.study", "adapt.cli", "detector", "memory"},
    "adapt.errors": {"adapt.novelty", "adapt.job", "adapt.agent", "adapt.study", "adapt.cli", "detector", "memory"},
}


def _room(module: str) -> str | None:
    """The most specific room of FORBIDDEN that ``module`` lives in."""
    parts = module.split(".")
    for k in range(len(parts), 0, -1):
        if ".".join(parts[:k]) in FORBIDDEN:
            return ".".join(parts[:k])
    return None


def _module_of(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}  # `from adapt import zoo`
    return out


def _sources() -> list[Path]:
    return sorted(p for pkg in ("adapt", "detector", "memory", "scenarios") for p in (ROOT / pkg).rglob("*.py"))


def _inside(target: str, room: str) -> bool:
    return target == room or target.startswith(room + ".")


@pytest.mark.parametrize("path", _sources(), ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_follow_the_rooms_rules(path):
    room = _room(_module_of(path))
    if room is None:
        return
    bad = sorted(t for t in _imports(path) for f in FORBIDDEN[room] if _inside(t, f) and not _inside(t, room))
    assert not bad, f"{path.relative_to(ROOT)} ({room}) imports {bad}"


def test_the_rules_see_lazy_imports(tmp_path):
    p = tmp_path / "m.py"
    p.write_text("def f():\n    from adapt.cli import main\n    import memory.store\n")
    assert {"adapt.cli", "adapt.cli.main", "memory.store"} <= _imports(p)
    assert _room("adapt.job.run") == "adapt.job" and _room("adapt.zoo") is None and _room("detector.model") == "detector"


@pytest.mark.parametrize("path", _sources(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_function_is_over_80_lines(path):
    long = [f"{n.name} ({n.end_lineno - n.lineno + 1} lines, line {n.lineno})" for n in ast.walk(ast.parse(path.read_text()))
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > 80]
    assert not long, f"{path.relative_to(ROOT)}: split {long}"


def _is_property(fn: ast.FunctionDef) -> bool:
    return any(ast.unparse(d) in ("property", "functools.cached_property", "cached_property") or
               ast.unparse(d).endswith((".setter", ".getter")) for d in fn.decorator_list)


@pytest.mark.parametrize("path", _sources(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_class_has_over_30_public_methods(path):
    """Properties read as attributes and are not counted."""
    big = []
    for n in ast.walk(ast.parse(path.read_text())):
        if isinstance(n, ast.ClassDef):
            public = [m.name for m in n.body if isinstance(m, (ast.FunctionDef, ast.AsyncFunctionDef))
                      and not m.name.startswith("_") and not _is_property(m)]
            if len(public) > 30:
                big.append(f"{n.name} ({len(public)})")
    assert not big, f"{path.relative_to(ROOT)}: {big} public methods; group them by object"
