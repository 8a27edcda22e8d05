"""Re-run mutmut's survivors and timeouts one by one, each in a fresh Python process.

Why: mutmut forks every mutant from a process that has already imported the code. Two kinds of result are
then unreliable (docs/mutation_testing.md):
- a mutant in a function that runs at import time (a module-level table built by a function call when
  the module loads) is never active in the forked test, so it "survives";
- a forked torch process can hang on a lock that was held at fork time, so a mutant "times out" whatever
  the tests would say.
Here each mutant runs in a new interpreter with MUTANT_UNDER_TEST set before anything is imported: killed
means some test of its function failed (mutmut's own test selection, or the whole selection of
pyproject.toml for import-time functions), survived means they all passed.

    .venv/bin/mutmut run && .venv/bin/python scripts/mutation_recheck.py [--names NAME ... [--tests ID ...]]

--names/--tests re-check given mutants against given tests only (e.g. the test written to kill them).

Writes mutants/recheck.json ({mutant: "killed" | "survived" | "timeout"}) and prints the final score.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MUTANTS = ROOT / "mutants"
PER_MUTANT_TIMEOUT_S = 600


def mutmut_results() -> dict[str, str]:
    """{mutant name: status} from `mutmut results --all true`."""
    out = subprocess.run(
        [str(ROOT / ".venv/bin/mutmut"), "results", "--all", "true"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    results = {}
    for line in out.splitlines():
        name, sep, status = line.strip().rpartition(": ")
        if sep and "__mutmut_" in name:
            results[name] = status
    return results


def selection() -> tuple[list[str], list[str]]:
    """(the test files of [tool.mutmut], the extra pytest args) from pyproject.toml."""
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["mutmut"]
    return cfg["pytest_add_cli_args_test_selection"], cfg["pytest_add_cli_args"]


def tests_for(name: str, stats: dict, files: list[str]) -> list[str]:
    """mutmut's own tests for the mutant's function; the whole selection for code that runs at import."""
    function = name.partition("__mutmut_")[0]
    tests = sorted(stats["tests_by_mangled_function_name"].get(function, ()))
    only_at_import = len(tests) <= 1 and function.split(".")[-1].startswith("x__")
    return files if not tests or only_at_import else tests


def run_one(name: str, tests: list[str], args: list[str]) -> str:
    env = {**os.environ, "PYTHONPATH": str(MUTANTS), "OMP_NUM_THREADS": "1"}
    env.pop("MUTANT_UNDER_TEST", None)
    if name:  # "" = no mutant: the unmutated code
        env["MUTANT_UNDER_TEST"] = name
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "pytest", *args, *tests],
            cwd=MUTANTS,
            env=env,
            capture_output=True,
            timeout=PER_MUTANT_TIMEOUT_S,
        )
    except subprocess.TimeoutExpired:
        return "timeout"
    return {0: "survived", 5: "no tests"}.get(proc.returncode, "killed")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--names", nargs="*", help="only these mutants (default: every survivor and timeout)")
    parser.add_argument(
        "--tests", nargs="*", help="run these tests (pytest ids) instead of mutmut's selection"
    )
    opts = parser.parse_args()
    results = mutmut_results()
    stats = json.loads((MUTANTS / "mutmut-stats.json").read_text())
    files, args = selection()
    # Today's tests against the mutated copy of the code: they must pass on the unmutated code first, or
    # every mutant would count as killed (the code changed since `mutmut run`: run it again).
    shutil.copytree(ROOT / "tests", MUTANTS / "tests", dirs_exist_ok=True)
    if run_one("", opts.tests or files, args) != "survived":
        sys.exit("the tests fail on mutants/'s unmutated code: the source changed since; rerun mutmut run")
    todo = opts.names or [n for n, s in results.items() if s in ("survived", "timeout", "suspicious")]
    out_file = MUTANTS / "recheck.json"
    rechecked = json.loads(out_file.read_text()) if out_file.exists() else {}
    for i, name in enumerate(todo, 1):
        rechecked[name] = run_one(name, opts.tests or tests_for(name, stats, files), args)
        print(f"[{i}/{len(todo)}] {rechecked[name]:8} {name}", flush=True)
        out_file.write_text(json.dumps(rechecked, indent=1, ensure_ascii=False))
    final = {**results, **rechecked}
    tested = [s for s in final.values() if s not in ("not checked", "skipped")]  # "no tests" counts as alive
    killed = sum(s == "killed" for s in tested)
    print(f"\n{killed}/{len(tested)} mutants killed ({100 * killed / max(len(tested), 1):.1f} %)")
    for name, status in sorted(final.items()):
        if status in ("survived", "timeout", "no tests"):
            print(f"  {status:8} {name}")


if __name__ == "__main__":
    main()
