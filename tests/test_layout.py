"""The package's import graph: module-level imports form no cycle, and each module imports in a fresh interpreter
whatever was imported before it."""

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"bvcf": "bvcf", "agents": "bvcf.agents", "tasks": "bvcf.tasks", "web": "bvcf.web"}


def modules() -> dict[str, Path]:
    found = {}
    for folder, package in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join([package, *parts])] = path
    return found


def module_level_imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The package's modules ``name`` imports at module level (not inside functions)."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    imported = set()
    for node in tree.body:
        targets = []
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            targets = [base] + [f"{base}.{alias.name}" for alias in node.names]
        for target in targets:
            while target and target not in known:
                target = target.rpartition(".")[0]
            if target and target != name:
                imported.add(target)
    return imported


def test_module_level_imports_form_no_cycle():
    found = modules()
    graph = {name: module_level_imports(name, path, set(found)) for name, path in found.items()}
    # a package imports its own submodules by design (bvcf imports bvcf.tasks to register them); skip parents
    graph = {name: {t for t in targets if not name.startswith(t + ".") and not (t.startswith(name + ".")
                                                                                 and name in FOLDERS.values())}
             for name, targets in graph.items()}
    state, cycles = {}, []

    def visit(node, stack):
        state[node] = "open"
        for target in sorted(graph.get(node, ())):
            if state.get(target) == "open":
                cycles.append(" -> ".join(stack[stack.index(target):] + [target]))
            elif target not in state:
                visit(target, stack + [target])
        state[node] = "done"

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


@pytest.mark.parametrize("first", ["bvcf.evaluate", "bvcf.report", "bvcf.registry", "bvcf.train", "bvcf.checkpoint",
                                   "bvcf.baselines.rl_ppo", "bvcf.bench", "bvcf.rollout"])
def test_every_module_imports_in_a_fresh_interpreter_after_any_first_one(first):
    names = [n for n in modules() if not n.endswith("__main__")]
    code = f"import importlib\nimportlib.import_module({first!r})\n" + "".join(
        f"importlib.import_module({n!r})\n" for n in names)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-3000:]


MEASURED_FIGURE = re.compile(r"\b\d+/100\b|\b\d+/\d+ held-out")


def test_no_measured_figure_sits_in_the_code():
    """Measurements live in docs/ and results/: a docstring says what a thing is, not what it scored."""
    found = [f"{path.relative_to(ROOT)}:{number}: {line.strip()}"
             for path in modules().values()
             for number, line in enumerate(path.read_text().splitlines(), 1) if MEASURED_FIGURE.search(line)]
    assert not found, "\n".join(found)
