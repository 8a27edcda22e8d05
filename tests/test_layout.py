"""The package layout: the policy core never imports a tool, and no module imports itself in a circle.

Read statically from the source (ast), so the test sees every import, including those inside functions.
"""

import ast
from pathlib import Path

import lerobot_policy_simvla

PACKAGE = Path(lerobot_policy_simvla.__file__).parent
TOOL_PACKAGES = ("envs", "dataset_tools", "tools")  # everything that depends on the core, never the reverse


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in PACKAGE.rglob("*.py")}


def imports_of(name: str) -> set[str]:
    """Package modules that `name` imports (absolute or relative, at any depth of its code)."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            targets = [base] + [f"{base}.{alias.name}" for alias in node.names]
        else:
            continue
        # a package's __init__ is not an edge: it only registers and re-exports
        found |= {t for t in targets if t in MODULES and t != name and MODULES[t].name != "__init__.py"}
    return found


def reachable(start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for dep in imports_of(todo.pop()) - seen:
            seen.add(dep)
            todo.append(dep)
    return seen


def test_the_modeling_module_reaches_no_tool():
    reached = reachable("lerobot_policy_simvla.modeling_simvla")
    assert (
        "lerobot_policy_simvla.checks" in reached and "lerobot_policy_simvla.vlm" in reached
    )  # the walk works
    tools = sorted(m for m in reached if m.split(".")[1] in TOOL_PACKAGES)
    assert not tools, f"the policy core imports tool modules: {tools}"


def test_no_core_module_imports_a_tool():
    core = [m for m, path in MODULES.items() if m.count(".") == 1 and path.name != "__init__.py"]
    assert len(core) >= 10
    for name in core:
        tools = sorted(m for m in imports_of(name) if m.split(".")[1] in TOOL_PACKAGES)
        assert not tools, f"{name} imports {tools}"


def test_the_import_graph_has_no_circle():
    for name in MODULES:
        assert name not in reachable(name), f"import circle through {name}"


def test_ruff_check_and_format_pass():
    """Lint like LeRobot: ruff's rules and formatter (pyproject.toml, line length 110) hold for the repo."""
    import subprocess
    import sys

    root = PACKAGE.parent
    for args in (["check", "."], ["format", "--check", "."]):
        proc = subprocess.run([sys.executable, "-m", "ruff", *args], cwd=root, capture_output=True, text=True)
        assert proc.returncode == 0, f"ruff {' '.join(args)}:\n{proc.stdout[-3000:]}{proc.stderr[-2000:]}"


def test_reliability_doc_lists_every_case():
    """docs/reliability.md lists each bad input of the suite's case tables, with its message."""
    import test_errors

    doc = (PACKAGE.parent / "docs" / "reliability.md").read_text()
    tables = (test_errors.BATCH_CASES, test_errors.PROCESSOR_CASES, test_errors.CHECKPOINT_CASES)
    missing = [case for table in tables for case in table if f"| {case} |" not in doc]
    assert not missing, f"docs/reliability.md lacks {missing}"
