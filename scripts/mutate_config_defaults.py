"""Mutation testing of SimVLAConfig's class-level defaults, which mutmut does not mutate (it only mutates code
inside functions). Each default is changed in the source, one at a time, and the contract tests run against
it; a default whose change no test notices is a survivor.

    .venv/bin/python scripts/mutate_config_defaults.py            # ≈ 15 s per field on a 2-core CPU
    .venv/bin/python scripts/mutate_config_defaults.py FIELD ...  # only these fields

Prints one line per field and the score; exits 1 if any mutant survives. The source file is restored after
each run (and on Ctrl-C).
"""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "lerobot_policy_simvla" / "configuration_simvla.py"
TESTS = ["tests/test_paper_contract.py", "tests/test_policy.py", "tests/test_action_head.py"]
SKIP = {  # defaults no test can pin: what the field is for is documented at the field
    "load_vlm_weights",  # True downloads the VLM, impossible offline; the tests pass False
    "noise_seed",  # None = lerobot's --seed; any int is as valid a default
    "train_seed",  # None = the run's --seed: pinned through lerobot-train (tests/test_train_cli.py)
}


def mutated(value: ast.expr) -> str | None:
    """Source of a changed default, or None for defaults that are not literals (field(...) factories)."""
    try:
        v = ast.literal_eval(value)
    except ValueError:
        return None
    if isinstance(v, bool):
        return repr(not v)
    if isinstance(v, int):
        return repr(v + 1)
    if isinstance(v, float):
        return repr(v * 2 if v else 0.5)
    if isinstance(v, str):
        return repr(v + "_mutant")
    if v is None:
        return "1"
    if isinstance(v, tuple):
        return repr((v[0] * 2 if v[0] else 0.5, *v[1:]))
    return None


def fields(source: str):
    tree = ast.parse(source)
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "SimVLAConfig")
    for node in cls.body:
        if isinstance(node, ast.AnnAssign) and node.value is not None and isinstance(node.target, ast.Name):
            yield node.target.id, node.value


def main() -> int:
    original = SOURCE.read_text()
    lines = original.splitlines(keepends=True)
    results, not_literal = {}, []
    try:
        only = set(sys.argv[1:])
        for name, value in fields(original):
            if only and name not in only:
                continue
            new = mutated(value)
            if new is None:
                not_literal.append(name)  # a module constant or a default_factory: see the contract test
            if name in SKIP or new is None:
                continue
            row, start, end = value.lineno - 1, value.col_offset, value.end_col_offset
            assert value.end_lineno == value.lineno, f"{name}: multi-line default"
            line = lines[row]
            SOURCE.write_text("".join(lines[:row] + [line[:start] + new + line[end:]] + lines[row + 1 :]))
            cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *TESTS]
            proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            results[name] = "killed" if proc.returncode else "SURVIVED"
            print(f"{name:28s} {ast.unparse(value):>40s} -> {new:40s} {results[name]}", flush=True)
    finally:
        SOURCE.write_text(original)
    killed = sum(r == "killed" for r in results.values())
    print(
        f"\nconfig defaults: {killed}/{len(results)} mutants killed; skipped (documented): {sorted(SKIP)}; "
        f"not literals (pinned by tests/test_paper_contract.py): {not_literal}"
    )
    return 0 if killed == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
