"""The package layout: the model math is plain torch, the policy core never imports a tool, and no module (of
the package or of benchmarks/) imports itself in a circle.

Read statically from the source (ast), so the test sees every import, including those inside functions (the
package's __init__ imports LeRobot, so a runtime check could not tell).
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


# The model math (the head, flow matching, the backbones, the CUDA graph, the precision rule): torch,
# transformers and each other, nothing of LeRobot, checks.py or compat.py, at any depth of their imports.
PLAIN_TORCH = ("action_head", "flow_matching", "vlm", "cuda_graph", "precision")
BENCHMARKS = {p.stem: p for p in (PACKAGE.parent / "benchmarks").glob("*.py")}


def imported_names(path: Path, package: str = "") -> set[str]:
    """Every dotted name `path` imports, absolute or relative (against `package`), at any depth."""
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
        found |= set(targets)
    return found


def imports_of(name: str) -> set[str]:
    """Package modules that `name` imports (absolute or relative, at any depth of its code)."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    # a package's __init__ is not an edge: it only registers and re-exports
    return {
        t
        for t in imported_names(path, package)
        if t in MODULES and t != name and MODULES[t].name != "__init__.py"
    }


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


def test_the_model_math_is_plain_torch():
    """The math modules and everything they import inside the package reach neither LeRobot nor the
    plugin's LeRobot-side modules: the head and the backbones can be read, tested and reused alone."""
    assert "lerobot_policy_simvla.action_head" in reachable("lerobot_policy_simvla.cuda_graph")  # walk works
    for short in PLAIN_TORCH:
        name = f"lerobot_policy_simvla.{short}"
        modules = {name} | reachable(name)
        glue = sorted(m for m in modules if m.rsplit(".", 1)[1] in ("checks", "compat", "modeling_simvla"))
        assert not glue, f"{name} reaches {glue}"
        for module in modules:
            package = module.rsplit(".", 1)[0]
            lerobot = sorted(
                t for t in imported_names(MODULES[module], package) if t.split(".")[0] == "lerobot"
            )
            assert not lerobot, f"{name} reaches LeRobot: {module} imports {lerobot}"


def test_the_benchmarks_import_no_circle():
    """benchmarks/ run as scripts and import each other by plain name (pytest's pythonpath has the folder)."""

    def deps(stem):
        return {t.split(".")[0] for t in imported_names(BENCHMARKS[stem])} & BENCHMARKS.keys() - {stem}

    assert "common" in deps("bench")  # the walk works
    for start in BENCHMARKS:
        seen, todo = set(), [start]
        while todo:
            for dep in deps(todo.pop()) - seen:
                seen.add(dep)
                todo.append(dep)
        assert start not in seen, f"benchmarks/: import circle through {start}.py"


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
    tables = (
        test_errors.BATCH_CASES,
        test_errors.PROCESSOR_CASES,
        test_errors.STATS_FILE_CASES,
        test_errors.CHECKPOINT_CASES,
    )
    missing = [case for table in tables for case in table if f"| {case} |" not in doc]
    assert not missing, f"docs/reliability.md lacks {missing}"


def config_field_rows() -> list[str]:
    """docs/reliability.md's config table, from the fields' own declarations (config_fields.knob)."""
    import dataclasses

    from lerobot_policy_simvla import SimVLAConfig

    return [
        f"| `{f.name}` | {f.metadata['accepts'].expected} |"
        for f in dataclasses.fields(SimVLAConfig)
        if "accepts" in f.metadata
    ]


def test_reliability_doc_gives_what_each_config_field_accepts_as_the_field_declares_it():
    """The config table of docs/reliability.md is the fields' declarations, row for row: a new field, a
    changed bound or a stale row fails here (the expected table is printed, to paste in)."""
    doc = (PACKAGE.parent / "docs" / "reliability.md").read_text()
    rows = [line for line in doc.splitlines() if line.startswith("| `") and line.count("|") == 3]
    expected = config_field_rows()
    assert [r for r in rows if r.split("`")[1] in {e.split("`")[1] for e in expected}] == expected, (
        "docs/reliability.md's config table should be:\n" + "\n".join(expected)
    )
