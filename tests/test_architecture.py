"""docs/ARCHITECTURE.md says what the code is: the same layers as the import contract, a line for
every folder, and a reason on every import placed inside a function where the rule wants one."""

from __future__ import annotations

import ast
import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ARCHITECTURE = ROOT / "docs" / "ARCHITECTURE.md"
PACKAGES = ("fmae_eval", "trainers")

# where an import inside a function needs no reason: the command line and the API
LAZY_ALLOWED = re.compile(r"^fmae_eval/(cli\.py|__main__\.py|__init__\.py|api\.py|api/|commands/)")
LAZY_REASON = re.compile(r"#\s*lazy:\s*\S")


def _contract_layers() -> list[str]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    contracts = config["tool"]["importlinter"]["contracts"]
    (layers,) = [c["layers"] for c in contracts if c["type"] == "layers"]
    return layers


def _fenced_after(marker: str) -> list[str]:
    text = ARCHITECTURE.read_text()
    after = text[text.index(marker):]
    block = re.search(r"```\n(.*?)```", after, flags=re.S)
    assert block is not None, f"no code block after {marker!r} in {ARCHITECTURE}"
    return [line for line in block.group(1).splitlines() if line.strip()]


def test_the_page_lists_the_contracts_layers() -> None:
    assert _fenced_after("<!-- layers:") == _contract_layers()


def test_every_module_is_in_a_layer() -> None:
    named = {m.strip() for layer in _contract_layers() for m in re.split(r"[|:]", layer)}
    tops = set()
    for package in PACKAGES:
        if package in named:
            continue
        for path in (ROOT / package).iterdir():
            if path.name.startswith(("_", ".")) and path.name != "__main__.py":
                continue
            if path.is_dir() and (path / "__init__.py").exists() or path.suffix == ".py":
                tops.add(f"{package}.{path.stem}")
    assert sorted(tops - named) == []


def test_the_page_has_a_line_for_every_folder() -> None:
    text = ARCHITECTURE.read_text()
    folders = [p for p in (ROOT / "fmae_eval").iterdir() if p.is_dir() and (p / "__init__.py").exists()]
    missing = [f"fmae_eval/{p.name}/" for p in folders if f"`fmae_eval/{p.name}/`" not in text]
    missing += [p for p in ("trainers/",) if f"`{p}`" not in text]
    assert missing == []


def _imports_inside_functions(path: Path) -> list[ast.stmt]:
    found: list[ast.stmt] = []

    def walk(node: ast.AST, inside: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if inside and isinstance(child, (ast.Import, ast.ImportFrom)):
                found.append(child)
            walk(child, inside or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)))

    walk(ast.parse(path.read_text()), False)
    return found


def test_imports_inside_functions_say_why() -> None:
    unexplained = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            relative = path.relative_to(ROOT).as_posix()
            if LAZY_ALLOWED.match(relative):
                continue
            lines = path.read_text().splitlines()
            for node in _imports_inside_functions(path):
                around = lines[node.lineno - 2 : (node.end_lineno or node.lineno)]
                if not any(LAZY_REASON.search(line) for line in around):
                    unexplained.append(f"{relative}:{node.lineno}")
    assert unexplained == [], "an import inside a function outside the CLI and the API needs a '# lazy: why' comment"
