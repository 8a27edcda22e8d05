"""Docs that cannot go stale (issue 42, item 4): what README.md, configs/README.md and docs/*.md name exists.

What is read: every inline code span, and every line of a fenced code block (a line continued with "\\" is
joined to the next). A line that says it is history is skipped whole: it holds one of HISTORY_MARKERS, e.g.
"`InputPreparer` (history: gone since 7ff76c2)" or "formerly `encode_context`".

test_every_name_a_doc_gives_exists. Each name of this project that is read must exist in the tree:
- a path (a word with a file extension, or one that starts with a top folder of the repo) exists at that
  path, or as the end of a path in the repo (a bare `checks.py`). Not checked: placeholders (<x>, $X, ~, ...,
  FILE, DIR), absolute paths, URLs, hub ids, what a run writes (GENERATED, each name with its writer) and
  outside files (ALLOWED);
- a test: `test_x` is a test function in tests/, in that file for `file.py::test_x`; `test_x*` is a
  prefix; pytest's `[param]` is dropped;
- a flag: `--policy.x` is a field of SimVLAConfig or of LeRobot's PreTrainedConfig (or path, type,
  discover_packages_path); `--env.x` a field of an env config of ours or of LeRobot's; a flag after one of
  our commands (simvla-*, python -m lerobot_policy_simvla..., the .py and .sh of benchmarks/, scripts/,
  examples/, tests/) is an option of that command: a "--x" string of its source or of a project module it
  imports, a `case` pattern of a shell script, a DEFAULT key of learning.py's run_parser, and for
  simvla-policy-server LeRobot's PolicyServerConfig fields. `simvla-preset x` needs configs/simvla_x.json
  (`simvla2_x`: configs/simvla2_x.json).
  Flags of outside commands (lerobot-*, torchrun, accelerate, pip, ...) and dotted flags other than
  --policy. and --env. (LeRobot's --dataset., --eval., ...; ours take none) are not ours. A flag with no
  command before it is an option of any of our commands, or ALLOWED;
- a code name: a span that is a dotted name (maybe with "(...)", "[key]", "=value" or a comparison after
  it), and any `lerobot_policy_simvla.x.y` (mutmut's `xǁClassǁmethod__mutmut_*` read as Class.method):
  - `module.name` of ours (`checks.check_values`, `lerobot_policy_simvla.vlm.InstructionTokens`): that
    module defines or imports the name;
  - `Class.member` of ours: a def, class attribute, dataclass field or self.x of that class or of a base
    of ours (a member only LeRobot's base has is ALLOWED);
  - `name` and `variable.name`: the (last) name is defined somewhere in our Python (package, tests,
    benchmarks, scripts, examples: defs, classes, assignments, fields, parameters), or an environment
    variable of our shell scripts;
  - not code names: plain values (a string constant of our code, e.g. `bfloat16`, `single`; an extra of
    pyproject.toml), dataset keys (`observation.*`, `action.*`), Python's keywords and builtins;
  - exempt: names qualified by an outside root (OUTSIDE_ROOTS: `torch.…`, `lerobot.…`) and the names in
    ALLOWED, grouped by whose they are.
Gone names of ours are fixed in the doc (to today's name) or marked as history, never added to ALLOWED.

test_no_paragraph_is_written_twice: a paragraph of three source lines or more (blank-line separated; a
list item is a paragraph of its own; code blocks, tables and headings are left out) appears once in all
these docs, compared with its whitespace collapsed.
"""

import ast
import builtins
import importlib.util
import keyword
import os
import re
from collections import defaultdict
from fnmatch import fnmatch
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "configs" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
CODE_DIRS = ("lerobot_policy_simvla", "tests", "benchmarks", "scripts", "examples")
HISTORY_MARKERS = ("(history)", "history:", "formerly", "was called", "renamed from", "gone since")

# What a run writes, not a file of the repo: a file name, or a path's first folder, by what writes it.
GENERATED = {
    "lerobot-train, save_pretrained (a checkpoint)": """config.json model.safetensors train_config.json
        checkpoints pretrained_model pretrained_model_ema training_state""",
    "lerobot-eval": "eval_info.json",
    "a LeRobot dataset": "meta info.json stats.json",
    "--output_dir, --out of lerobot-* and benchmarks/*.py": """outputs results.json results.png timing.json
        replay_metrics.json record_attempts.json bench.json rollout.json""",
    "scripts/gpu_check.sh, scripts/gpu_bundle.sh": "build summary.txt summary.json gpu_check.tgz [1-8]_*.*",
    "scripts/setup_vulkan.sh": ".vulkan env.sh lvp_icd.json",
    "mutmut": "mutants",
    "simvla-convert --out": "simvla_libero_converted converted converted_single",
    "pip install (the wheel: pyproject's package-dir)": "lerobot_policy_simvla/configs",
}
# Names of outside code, and values that name no code, by whose they are (each one needed by a doc).
ALLOWED = {
    "LeRobot": """EpisodeAwareSampler LiberoProcessorStep PolicyServer RTCConfig LeRobotDataset DatasetConfig
        make_pre_post_processors euler_integrate serve register_third_party_plugins publish_trained_model
        remove_feature gather_fsdp_state_dicts save_pretrained _no_split_modules queue_threshold sum_reward
        QUANTILES dp_shard --seed --resume --eval_freq --checkpoint_format --use_policy_training_preset
        --use_torch_compile --policy_device --push-to-hub""",
    "LeRobot's SmolVLA and ACT": """max_state_dim max_action_dim resize_imgs_with_padding
        pretrained_backbone_weights --policy.expert_width_multiplier""",
    "the authors' SimVLA code": """train_smolvlm.py *_lerobot.sh train_smolvlm_{small,large}_lerobot.sh
        libero_norm.json norm_stats/libero_norm.json --camera_mode camera_mode single dual
        learning_coef""",
    "torch, accelerate, transformers": """FlopCounterMode FullyShardedDataParallelPlugin fully_shard
        FULL_SHARD Shard DistributedType MULTI_CPU requires_grad get_state_dict set_state_dict
        max_memory_allocated offload_to_cpu use_orig_params sync_module_states find_unused_parameters
        Idefics3DecoderLayer SiglipEncoderLayer out_proj ACCELERATE_USE_FSDP no fp16 --main_process_port
        --nnodes --node_rank --rdzv-endpoint""",
    "ManiSkill, SimplerEnv, gymnasium": """SyncVectorEnv get_language_instruction widowx250s overhead_camera
        bridge_v2_real2sim""",
    "mutmut": "do_not_mutate_patterns process_isolation",
    "shell, OS, Python packages": "lscpu libvulkan1 libdrm2 twine --no-deps",
}
GENERATED_NAMES = {name for names in GENERATED.values() for name in names.split()}
ALLOWED_NAMES = {name for names in ALLOWED.values() for name in names.split()}
OUTSIDE_ROOTS = {"lerobot", "torch", "transformers", "accelerate", "numpy", "os", "sys", "FSDP", "DDP"}
PYTHON = set(keyword.kwlist) | set(dir(builtins))
OUTSIDE_COMMANDS = ("lerobot-", "lerobot.", "torchrun", "accelerate", "pip", "mutmut", "ruff", "git", "nice")
EXTENSIONS = "py|md|json|sh|yaml|yml|toml|safetensors|png|txt|log|tgz|jsonl|whl|distcp|meta"
FILE = rf"[\w.~$<>{{}},*…-]*[\w*}}]\.(?:{EXTENSIONS})(?![\w.])"  # a name with an extension
PATH_RE = re.compile(rf"(?<![\w/.:-])(?:{FILE}|[\w.-]+/[\w./<>*…-]*)")  # or a word with a slash
TEST_RE = re.compile(r"(?:([\w/]*test_\w+\.py)::)?\b(test_\w+)(\*?)(?![\w.])")
FLAG_RE = re.compile(r"(?<![\w-])--[A-Za-z<*][\w.<*-]*")
NAME_RE = re.compile(r"@?([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*)(?:\(.*\)|\[.*\]|\s*(?:[=!<>]=|[=<>])\s*.+)?")
QUALIFIED_RE = re.compile(r"lerobot_policy_simvla(?:\.[\wǁ]+)+")


def doc_lines():
    """(doc, line number, text, in a code block) of each inline code span and each code block line."""
    for doc in DOCS:
        fence, start, joined, history = False, 0, "", 0  # history: the level of the heading marking it
        for number, line in enumerate(doc.read_text().splitlines(), 1):
            heading = re.match(r"(#+)\s", line) if not fence else None
            if heading and history and len(heading.group(1)) <= history:
                history = 0
            if heading and any(marker in line.lower() for marker in HISTORY_MARKERS):
                history = len(heading.group(1))
            if line.lstrip().startswith("```"):
                fence = not fence
            elif history or any(marker in line.lower() for marker in HISTORY_MARKERS):
                continue
            elif fence:
                start, joined = start or number, joined + line.rstrip("\\") + " "
                if not line.endswith("\\"):
                    yield doc, start, joined.strip(), True
                    start, joined = 0, ""
            else:
                yield from ((doc, number, span.strip(), False) for span in re.findall(r"`([^`]+)`", line))


class Tree:
    """What the project has and defines, read from its files (with `ast`; nothing is imported)."""

    def __init__(self):
        self.files = []  # every file and folder, relative to the root, but .git and the folders git ignores
        ignored = [".git", *(line.strip("/") for line in (ROOT / ".gitignore").read_text().split())]
        for folder, dirs, files in os.walk(ROOT):
            dirs[:] = sorted(d for d in dirs if not any(fnmatch(d, pattern) for pattern in ignored))
            rel = Path(folder).relative_to(ROOT).as_posix()
            self.files += [name if rel == "." else f"{rel}/{name}" for name in dirs + files]
        self.modules: dict[str, set[str]] = {}  # module file -> the names it defines or imports
        self.classes: dict[str, set[str]] = defaultdict(set)  # class -> its members
        self.fields: dict[str, set[str]] = defaultdict(set)  # class -> its annotated (dataclass) fields
        self.bases: dict[str, list[str]] = {}
        self.names, self.strings = set(), set()  # every name defined anywhere; identifier-like strings
        self.tests: dict[str, set[str]] = defaultdict(set)  # test file name -> its test functions
        self.flags: dict[str, set[str]] = {}  # command source -> its flags
        self.imports: dict[str, set[str]] = {}
        for rel in self.files:
            if rel.endswith(".py") and rel.startswith(CODE_DIRS) and "/fixtures/" not in rel:
                self._read_python(rel)
            elif rel.endswith(".sh"):
                text = (ROOT / rel).read_text()
                self.flags[rel] = set(re.findall(r"^\s*(--[\w-]+)[\s|]*(?:-\w\s*)?\)", text, flags=re.M))
                self.names |= set(re.findall(r"\b[A-Z][A-Z0-9_]{2,}\b", text))  # its environment variables
        self.flags["lerobot_policy_simvla/tools/policy_server.py"] |= {  # it runs LeRobot's serve()
            "--" + f for f in _lerobot_fields("async_inference/configs.py", "PolicyServerConfig")
        }
        self.config_fields = _lerobot_fields("configs/policies.py", "PreTrainedConfig")
        self.config_fields |= self.fields["SimVLAConfig"] | {"path", "type", "discover_packages_path"}
        ours = [fields for cls, fields in self.fields.items() if cls.endswith("EnvConfig")]
        self.env_fields = set().union(*ours) | _lerobot_fields("envs/configs.py") | {"type"}
        pyproject = (ROOT / "pyproject.toml").read_text()
        self.scripts = dict(re.findall(r'^(simvla-[\w-]+) = "([\w.]+):', pyproject, flags=re.M))
        extras = pyproject.split("[project.optional-dependencies]")[1].split("\n[")[0]
        self.extras = set(re.findall(r"^([\w-]+) = \[", extras, flags=re.M))
        k_expression = re.search(r'"-k", "([^"]*)"', pyproject).group(1)  # the mutation run's test selection
        self.k_words = set(re.findall(r"\w+", k_expression)) - {"not", "and", "or"}

    def _read_python(self, rel: str) -> None:
        tree = ast.parse((ROOT / rel).read_text())
        flags, self.imports[rel] = set(), set()
        self.names.add(Path(rel).stem)
        for node in ast.walk(tree):
            self.names |= _defined(node)
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                if re.fullmatch(r"--[\w-]+=?", node.value):
                    flags.add(node.value.rstrip("="))
                elif re.fullmatch(r"[\w.-]+", node.value):
                    self.strings.add(node.value)
            elif isinstance(node, ast.Import | ast.ImportFrom):
                self.imports[rel] |= {a.name.split(".")[-1] for a in node.names}
                self.imports[rel].add((getattr(node, "module", None) or "").split(".")[-1])
            elif isinstance(node, ast.Assign) and [getattr(t, "id", "") for t in node.targets] == ["DEFAULT"]:
                keys = [k.arg for k in getattr(node.value, "keywords", []) if k.arg]  # DEFAULT = dict(...)
                flags |= {"--" + key.replace("_", "-") for key in keys}  # learning.run_parser: a flag each
        self.flags[rel] = flags
        self.modules[rel] = set().union(*map(_defined, tree.body))
        imported = [alias for node in tree.body for alias in getattr(node, "names", [])]
        self.modules[rel] |= {(alias.asname or alias.name).split(".")[0] for alias in imported}
        for cls in (n for n in tree.body if isinstance(n, ast.ClassDef)):
            self.bases[cls.name] = [getattr(b, "id", getattr(b, "attr", "")) for b in cls.bases]
            self.classes[cls.name] |= set().union(*map(_defined, cls.body))  # defs, class attributes, fields
            self.fields[cls.name] |= {f.target.id for f in cls.body if isinstance(f, ast.AnnAssign)}
            self.classes[cls.name] |= {  # and self.x = ...
                t.attr for t in ast.walk(cls) if isinstance(t, ast.Attribute) and isinstance(t.ctx, ast.Store)
            }
            if rel.startswith("tests/test_"):
                self.tests[Path(rel).name] |= {n for n in self.classes[cls.name] if n.startswith("test_")}
        if rel.startswith("tests/test_"):
            self.tests[Path(rel).name] |= {n for n in self.modules[rel] if n.startswith("test_")}

    def module(self, parts: list[str]) -> tuple[str | None, list[str]]:
        """The module file a dotted name starts with, and the rest of the name: `lerobot_policy_simvla.a.b`
        (packages followed down) or the short `checks.check_values`."""
        if parts[0] != "lerobot_policy_simvla":
            files = [f for f in self.modules if Path(f).stem == parts[0]]
            return (files[0], parts[1:]) if files and len(parts) > 1 else (None, parts)
        path, parts = parts[0], parts[1:]
        while parts and f"{path}/{parts[0]}" in self.files:
            path, parts = f"{path}/{parts[0]}", parts[1:]
        if parts and f"{path}/{parts[0]}.py" in self.modules:
            return f"{path}/{parts[0]}.py", parts[1:]
        return f"{path}/__init__.py", parts

    def members(self, cls: str) -> set[str]:
        """A class's members, with those of its bases of ours."""
        bases = [b for b in self.bases.get(cls, []) if b in self.classes and b != cls]
        return self.classes[cls].union(*map(self.members, bases))

    def command_flags(self, source: str) -> set[str]:
        """A command's flags: those of its source and of the project modules it imports."""
        names = self.imports.get(source, ())
        return self.flags[source].union(*(flags for f, flags in self.flags.items() if Path(f).stem in names))

    def command_source(self, word: str) -> str | None:
        """The file of ours a command word runs: a console script, a module, a script."""
        module = self.scripts.get(word) or (word if word.startswith("lerobot_policy_simvla.") else None)
        source = module.replace(".", "/") + ".py" if module else word.removeprefix("./")
        return source if source in self.flags and source.startswith(CODE_DIRS) else None


def _defined(node) -> set[str]:
    """The names one AST node defines: a def or class, an assignment's targets (x.y = sets y), a parameter."""
    if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
        return {node.name}
    if isinstance(node, ast.arg):
        return {node.arg}
    if isinstance(node, ast.Assign):
        targets = node.targets
    elif isinstance(node, ast.AnnAssign | ast.AugAssign | ast.For | ast.NamedExpr):
        targets = [node.target]
    else:
        return set()
    subs = [sub for target in targets for sub in ast.walk(target)]
    return {getattr(s, "id", None) or s.attr for s in subs if isinstance(s, ast.Name | ast.Attribute)}


def _lerobot_fields(rel: str, cls: str | None = None) -> set[str]:
    """The dataclass fields of LeRobot's classes in one of its files (read, not imported)."""
    path = Path(importlib.util.find_spec("lerobot").submodule_search_locations[0]) / rel
    body = ast.parse(path.read_text()).body
    classes = [node for node in body if isinstance(node, ast.ClassDef) and cls in (None, node.name)]
    return {f.target.id for c in classes for f in c.body if isinstance(f, ast.AnnAssign)}


def check_path(tree: Tree, word: str) -> str | None:
    """Why a path a doc names is not in the repo (None: it is, or it is not the repo's)."""
    word = word.rstrip(".,:;)").removeprefix("./")
    first, name = word.split("/")[0], word.rstrip("/").split("/")[-1]
    if re.search(r"[<>$~…]|\.\.\.|://|\b(FILE|DIR)\b", word) or word.startswith("/") or word in ALLOWED_NAMES:
        return None
    if any(fnmatch(part, written) for part in (first, name, word.rstrip("/")) for written in GENERATED_NAMES):
        return None
    if "/" in word and "." not in name and first not in {f.split("/")[0] for f in tree.files}:
        return None  # a hub id, or a folder elsewhere: HuggingFaceVLA/libero
    pattern = re.escape(word.rstrip("/")).replace(r"\*", "[^/]*")
    pattern = re.sub(r"\\\{([^}]*)\\\}", lambda m: "(" + m.group(1).replace(",", "|") + ")", pattern)
    return None if any(re.fullmatch(f"(.*/)?{pattern}", f) for f in tree.files) else "no such file or folder"


def check_test(tree: Tree, file: str, name: str, prefix: str) -> str | None:
    """Why a test a doc names is not in tests/."""
    groups = [tree.tests.get(Path(file).name, set())] if file else tree.tests.values()
    if any(name in tests or (prefix and any(t.startswith(name) for t in tests)) for tests in groups):
        return None
    return f"no such test in {file or 'tests/'}"


def check_flag(tree: Tree, flag: str, command: str | None) -> str | None:
    """Why a flag is not an option of its command (None: it is, or the flag is not ours)."""
    name = flag.split("=")[0].rstrip(".")
    space, _, field = name[2:].partition(".")
    if re.search(r"[<*]", name) or name in ALLOWED_NAMES or (field and space not in ("policy", "env")):
        return None  # a placeholder, or LeRobot's: --dataset.x, --eval.x, ...
    if space == "policy" and field:
        return None if field in tree.config_fields else "not a field of SimVLAConfig or PreTrainedConfig"
    if space == "env" and field:
        return None if field in tree.env_fields else "not a field of an env config, ours or LeRobot's"
    if command == "outside":
        return None
    flags = tree.command_flags(command) if command else set().union(*tree.flags.values())
    return None if name in flags else f"not an option of {command or 'any command of ours'}"


def check_command(tree: Tree, text: str) -> list[tuple[str, str | None]]:
    """(flag, why) for each flag of a command line, checked against the command it follows; and presets."""
    problems = []
    text = re.sub(r"\$\(which ([\w-]+)\)", r"\1", text)
    for part in [*re.findall(r"\$\(([^)]*)\)", text), re.sub(r"\$\([^)]*\)", "X", text)]:
        command = None
        for word in re.findall(r"\"[^\"]*\"|'[^']*'|\S+", part.split(" #")[0]):
            word = word.removeprefix(".venv/bin/").lstrip("[(")
            if word in {"&&", "||", ";", "|"}:
                command = None
            elif word.startswith("--"):
                flags = FLAG_RE.findall(word.split("=")[0])
                problems += [(flag, check_flag(tree, flag, command)) for flag in flags]
            elif source := tree.command_source(word):
                command = source
            elif word.startswith(OUTSIDE_COMMANDS):
                command = "outside"
        for preset in re.findall(r"simvla-preset\s+([\w-]+)", part):
            stem = preset if preset.startswith("simvla2_") else f"simvla_{preset}"
            missing = f"configs/{stem}.json" not in tree.files
            problems.append(
                (f"simvla-preset {preset}", "no such configs/simvla_<name>.json" if missing else None)
            )
    return problems


def check_name(tree: Tree, span: str) -> str | None:
    """Why a span that is a (dotted) code name names nothing of ours (None: it does, or is not ours)."""
    match = NAME_RE.fullmatch(span)
    if not match or PATH_RE.fullmatch(span):
        return None
    dotted = match.group(1)
    parts = dotted.split(".")
    if {parts[0], span, dotted} & (OUTSIDE_ROOTS | PYTHON | ALLOWED_NAMES | {"observation", "action"}):
        return None  # outside code, or a dataset key
    if dotted in tree.k_words:
        tests = [t for file_tests in tree.tests.values() for t in file_tests]
        return None if any(dotted in t for t in tests) else "in no test's name"
    if dotted in tree.strings or dotted in tree.extras:
        return None  # a plain value
    module, parts = tree.module(parts)
    if module is not None:
        if not parts:
            return None
        if parts[0] not in tree.modules.get(module, ()):
            return f"{module} has no {parts[0]}"
        if len(parts) == 1:
            return None
    if parts[0] in tree.classes and len(parts) > 1:
        if parts[1] in tree.members(parts[0]) or f"{parts[0]}.{parts[1]}" in ALLOWED_NAMES:
            return None
        return f"class {parts[0]} has no member {parts[1]}"
    return None if module or parts[-1] in tree.names else "defined nowhere in our code"


def findings(tree: Tree) -> list[str]:
    """Each name a doc gives that the tree lacks, as 'doc:line: `name`: why'."""
    found = []
    for doc, number, text, in_code in doc_lines():
        problems = [(word, check_path(tree, word)) for word in PATH_RE.findall(text)]
        tests = TEST_RE.findall(text)
        problems += [(f"{f}::{n}" if f else n, check_test(tree, f, n, star)) for f, n, star in tests]
        problems += check_command(tree, text)
        for name in QUALIFIED_RE.findall(text):  # mutmut's names: module.xǁClassǁmethod__mutmut_3
            name = re.sub(r"xǁ(\w+)ǁ(\w+?)__mutmut_\w*", r"\1.\2", name.rstrip(".")).replace("ǁ", ".")
            problems.append((name, check_name(tree, name)))
        for module, names in re.findall(r"from (lerobot_policy_simvla[\w.]*) import ([\w, ]+)", text):
            dotted = [f"{module}.{name.strip()}" for name in names.split(",")]
            problems += [(name, check_name(tree, name)) for name in dotted]
        if re.fullmatch(r"simvla-[\w-]+", text) and text not in tree.scripts:
            problems.append((text, "not a [project.scripts] entry"))
        if not in_code and not text.startswith("test_"):
            problems.append((text, check_name(tree, text)))
        stale = {name: why for name, why in problems if why}  # each name once per line
        found += [f"{doc.relative_to(ROOT)}:{number}: `{name}`: {why}" for name, why in stale.items()]
    return found


def test_every_name_a_doc_gives_exists():
    stale = findings(Tree())
    assert not stale, f"{len(stale)} names in the docs that the tree does not have:\n" + "\n".join(stale)


def paragraphs(doc: Path):
    """(first line, text) of each paragraph of three lines or more, whitespace collapsed."""
    block, start, fence = [], 0, False
    for number, line in enumerate([*doc.read_text().splitlines(), ""], 1):
        text = line.strip()
        fence ^= text.startswith("```")
        prose = bool(text) and not fence and not text.startswith(("```", "|", "#"))
        if not prose or re.match(r"([-*+]|\d+\.)\s", text):  # a paragraph ends; a list item starts one
            if len(block) >= 3:
                yield start, " ".join(" ".join(block).split())
            block = []
        if prose:
            start = start if block else number
            block.append(text)


def test_no_paragraph_is_written_twice():
    first, twice = {}, []
    for doc in DOCS:
        for number, text in paragraphs(doc):
            where = f"{doc.relative_to(ROOT)}:{number}"
            if text in first:
                twice.append(f"{where} repeats {first[text]}: {text[:90]}…")
            first.setdefault(text, where)
    assert not twice, "paragraphs written twice:\n" + "\n".join(twice)


def quickstart_minutes(seconds) -> str:
    """docs/quickstart_results.json's seconds as the docs give them: to 0.1 min, or whole minutes for a run
    recorded rounded to the minute (a multiple of 60), or a range "a–b" for a [low, high] pair."""
    if isinstance(seconds, list):
        return "–".join(quickstart_minutes(s) for s in seconds)
    return f"{seconds // 60}" if seconds % 60 == 0 else f"{seconds / 60:.1f}"


def test_the_quickstart_times_in_the_docs_are_those_of_its_results_json():
    """Each run of docs/quickstart_results.json is a row of the README's table and a line of the script's
    docstring, with its CPU, date, precision and stage times."""
    import json

    runs = json.loads((ROOT / "docs" / "quickstart_results.json").read_text())["runs"]
    readme, script = (
        (ROOT / "README.md").read_text(),
        (ROOT / "examples" / "libero_quickstart.py").read_text(),
    )
    stages = ("record_s", "train_s", "eval_trained_s", "eval_untrained_s")
    for run in runs:
        m = {stage: quickstart_minutes(run[stage]) for stage in stages}
        # a run without total_s: the sum of its stages, a range where a stage was recorded as one
        ranges = [run[stage] if isinstance(run[stage], list) else [run[stage]] * 2 for stage in stages]
        low, high = (sum(r[i] for r in ranges) for i in (0, 1))
        total = quickstart_minutes(run.get("total_s") or (low if low == high else [low, high]))
        success = " / ".join(
            f"{100 * k // n} % ({k}/{n})" for k, n in (run["success_trained"], run["success_untrained"])
        )
        cpu = run["cpu"].removeprefix("2-core ")
        row = (
            f"| {cpu}, {run['date']} | {run['precision']} | {m['record_s']} min | {m['train_s']} min | "
            f"{m['eval_trained_s']} min | {m['eval_untrained_s']} min | **{total} min** | {success} |"
        )
        assert row in readme, f"README.md lacks the quick-start row of {run['date']}:\n{row}"
        line = (
            f"{cpu}, {run['date']}, {run['precision']}: record {m['record_s']}, train {m['train_s']}, "
            f"evaluate {m['eval_trained_s']} + {m['eval_untrained_s']}, {total} min in all"
        )
        assert line in " ".join(script.split()), (
            f"the quick-start's docstring lacks the run of {run['date']}:\n{line}"
        )
