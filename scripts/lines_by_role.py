"""The core package's lines by role, at one or more git revisions, by one stated rule:

    python scripts/lines_by_role.py c3f6174 HEAD

The core is the package's top-level modules (lerobot_policy_simvla/*.py; not dataset_tools/ or tools/).
Blank lines are not counted. A line of a docstring, or a line that is only a comment, is "docs and
comments". Every other line takes the role of the innermost function or class around it whose name has a
role (VALIDATION_NAMES, or a name in MODEL_NAMES), else the role of its file (FILE_ROLES), else "LeRobot
glue".
"""

import ast
import re
import subprocess
import sys
from collections import Counter

CORE = "lerobot_policy_simvla"
ROLES = ("math", "LeRobot glue", "validation", "compatibility", "docs and comments")
FILE_ROLES = {  # the model in plain torch, and the two files whose purpose is one role
    "action_head.py": "math",
    "flow_matching.py": "math",
    "cuda_graph.py": "math",
    "vlm.py": "math",
    "checks.py": "validation",
    "compat.py": "compatibility",
}
MODEL_NAMES = {"SimVLA", "head_from_config", "ModelInputs", "DeviceConstants"}  # modeling_simvla's model
VALIDATION_NAMES = re.compile(r"^_?(check|validate|refuse)_|^_refuse")  # a check, wherever it lives


def git_files(rev: str) -> dict[str, str]:
    names = subprocess.run(
        ["git", "ls-tree", "--name-only", f"{rev}:{CORE}"], capture_output=True, text=True, check=True
    ).stdout.split()
    return {
        name: subprocess.run(["git", "show", f"{rev}:{CORE}/{name}"], capture_output=True, text=True).stdout
        for name in names
        if name.endswith(".py")
    }


def docstring_lines(tree: ast.Module) -> set[int]:
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if (
                isinstance(first, ast.Expr)
                and isinstance(first.value, ast.Constant)
                and isinstance(first.value.value, str)
            ):
                lines.update(range(first.lineno, first.end_lineno + 1))
    return lines


def named_role(name: str) -> str | None:
    if VALIDATION_NAMES.search(name):
        return "validation"
    return "math" if name in MODEL_NAMES else None


def count(file: str, source: str) -> Counter:
    tree = ast.parse(source)
    role_of_line = {}

    def visit(node, role):
        for child in ast.iter_child_nodes(node):
            inner = role
            if isinstance(child, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
                inner = named_role(child.name) or role
                first = child.decorator_list[0].lineno if child.decorator_list else child.lineno
                for line in range(first, child.end_lineno + 1):
                    role_of_line[line] = inner
            visit(child, inner)

    file_role = FILE_ROLES.get(file, "LeRobot glue")
    visit(tree, file_role)
    docs = docstring_lines(tree)
    counts = Counter()
    for number, line in enumerate(source.splitlines(), 1):
        if not line.strip():
            continue
        if number in docs or line.strip().startswith("#"):
            counts["docs and comments"] += 1
        else:
            counts[role_of_line.get(number, file_role)] += 1
    return counts


def main(revs: list[str]) -> None:
    print(f"| revision | files | lines | {' | '.join(ROLES)} |")
    print("|---|---|---|" + "---|" * len(ROLES))
    for rev in revs:
        files = git_files(rev)
        total = sum((count(name, source) for name, source in files.items()), Counter())
        n = sum(total.values())
        cells = " | ".join(f"{total[r]} ({100 * total[r] / n:.0f} %)" for r in ROLES)
        print(f"| {rev} | {len(files)} | {n} | {cells} |")


if __name__ == "__main__":
    main(sys.argv[1:] or ["HEAD"])
