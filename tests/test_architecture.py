"""The house rules of docs/ARCHITECTURE.md, checked on the source: the import graph between packages
(parsed with ast, lazy imports inside functions included) and the size of files under services/ and common/."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest
from fixtures.paths import REPO_ROOT

ROOT = REPO_ROOT
PACKAGES = ("common", "synth", "services", "evaluation", "bench", "weaksight")
# the floors: a package imports only from floors below its own (and from itself)
LAYER = {"common": 0, "synth": 1, "services": 2, "evaluation": 3, "bench": 3, "weaksight": 4}
SAME_FLOOR_OK = {("bench", "evaluation")}  # a benchmark may score with the evaluation code, not the reverse

MAX_LINES = 500
REASON = "500 lines"  # a longer file says why in its module docstring ("Longer than 500 lines because ...")
# longer today without a reason; each is being split (issue 12). Remove an entry once its file is short.
TOO_LONG_TODAY: dict[str, str] = {}


def package_of(module: str) -> str | None:
    """common, synth, services.<name>, evaluation, bench, weaksight; None for anything else."""
    parts = module.split(".")
    if parts[0] not in PACKAGES:
        return None
    return f"services.{parts[1]}" if parts[0] == "services" and len(parts) > 1 else parts[0]


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path) -> list[tuple[str, int]]:
    """(imported module, line) for every import in the file, relative ones resolved."""
    mod = module_name(path)
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.append((target, node.lineno))
            # `from services import labeler` names a package through its attribute
            out += [(f"{target}.{a.name}", node.lineno) for a in node.names if target in PACKAGES]
    return out


def source_files() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


@functools.cache
def package_edges() -> dict[tuple[str, str], list[str]]:
    """(importer, imported) package -> where ('file:line')."""
    edges: dict[tuple[str, str], list[str]] = {}
    for path in source_files():
        src = package_of(module_name(path))
        for target, line in imports_of(path):
            dst = package_of(target)
            if dst is not None and src is not None and dst != src and dst != "services":
                edges.setdefault((src, dst), []).append(f"{path.relative_to(ROOT)}:{line}")
    return edges


def floor(package: str) -> int:
    return LAYER[package.split(".")[0]]


def test_the_parser_sees_lazy_and_relative_imports(tmp_path: Path):
    assert package_of("services.trainer.core") == "services.trainer"
    assert package_of("numpy") is None
    edges = package_edges()
    # services/bridge/core.py imports the synthetic world inside a function: still an edge
    assert ("services.bridge", "synth") in edges


def test_no_service_imports_another_service():
    bad = {
        k: v
        for k, v in package_edges().items()
        if k[0].startswith("services.") and k[1].startswith("services.")
    }
    assert bad == {}, "services stand side by side; shared code goes to common/"


def test_services_do_not_import_the_application_benchmarks_or_evaluation():
    bad = {
        k: v
        for k, v in package_edges().items()
        if k[0].startswith("services.") and k[1] in ("weaksight", "bench", "evaluation")
    }
    assert bad == {}


def test_common_imports_nothing_above_it():
    bad = {k: v for k, v in package_edges().items() if k[0] == "common"}
    assert bad == {}


def test_every_import_goes_down_a_floor():
    bad = {
        k: v
        for k, v in package_edges().items()
        if floor(k[1]) > floor(k[0])
        or (
            floor(k[1]) == floor(k[0]) and k[0].split(".")[0] != k[1].split(".")[0] and k not in SAME_FLOOR_OK
        )
    }
    assert bad == {}, "layers: common < synth < services < evaluation, bench < weaksight"


def test_no_cycles_between_packages():
    graph: dict[str, set[str]] = {}
    for a, b in package_edges():
        graph.setdefault(a, set()).add(b)
    state: dict[str, int] = {}  # 1 visiting, 2 done

    def visit(n: str, path: list[str]) -> list[str] | None:
        state[n] = 1
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return [*path, n, m]
            if m not in state and (cycle := visit(m, [*path, n])):
                return cycle
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state:
            assert (cycle := visit(n, [])) is None, " -> ".join(cycle)


def _lines(path: Path) -> int:
    return len(path.read_text().splitlines())


def _says_why(path: Path) -> bool:
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    return REASON in doc


@pytest.mark.parametrize("folder", ["services", "common"])
def test_no_long_file_without_a_reason(folder: str):
    long = {
        str(p.relative_to(ROOT)): _lines(p)
        for p in (ROOT / folder).rglob("*.py")
        if _lines(p) > MAX_LINES and not _says_why(p)
    }
    unexplained = {f: n for f, n in long.items() if f not in TOO_LONG_TODAY}
    assert unexplained == {}, f"over {MAX_LINES} lines: split them, or say why in the module docstring"


def test_the_list_of_long_files_is_current():
    stale = {
        f: _lines(ROOT / f)
        for f in TOO_LONG_TODAY
        if not (ROOT / f).exists() or _lines(ROOT / f) <= MAX_LINES or _says_why(ROOT / f)
    }
    assert stale == {}, "these are short now (or say why): remove them from TOO_LONG_TODAY"


TESTS = ROOT / "tests"


def test_tests_mirror_the_packages():
    """Every test file sits in the folder of the package it tests (tests/common, tests/services/<name>, ...);
    only this file, which checks the whole tree, stays at the top."""
    loose = sorted(p.name for p in TESTS.glob("test_*.py") if p.name != Path(__file__).name)
    assert loose == [], f"tests at the top of tests/: move them into the folder of their package: {loose}"
    folders = {p.parent.relative_to(TESTS).as_posix() for p in TESTS.rglob("test_*.py")} - {"."}
    services = {p.name for p in (ROOT / "services").iterdir() if (p / "__init__.py").exists()}
    known = {f for f in PACKAGES if f != "services"} | {f"services/{s}" for s in services}
    assert folders - known == set(), f"test folders that are no package: {sorted(folders - known)}"
