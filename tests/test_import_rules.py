"""The house's dependency rules, checked on the source tree's import graph (issue 14).

A static check: every `.py` of the eight packages is parsed (ast, nothing imported) and every
import it holds, at module level or inside a function, and every `importlib.import_module` of a
literal name, is held to `RULES`:

| module | may import of ours | why |
| --- | --- | --- |
| `schemas.*` | `schemas` | the wire contract and the neutral cores (geometry, kinematics, social force, shell plumbing) |
| `edge_node.*` | `schemas`, `edge_node` | the ISN; simulated sources and detectors plug in from outside |
| `central_layer.planning.*` | `schemas`, `central_layer.planning`; third party: numerical libraries only | the planners are pure numerics |
| `central_layer.*` | `schemas`, `central_layer`, `edge_node.pose`, `edge_node.camera` | the CL solves with the edge node's pure pose cores, never its shell, sources or detectors |
| `app_layer.*` | `schemas`, `app_layer` | the bridge; simulated drivers plug in from outside |
| `sim.*` | `schemas`, `sim`, the cores of `edge_node`, `central_layer`, `app_layer` (not their `node` shells) | the simulated world uses cores; nothing but the CLI, bench and tests uses it |
| `recorder.*` | `schemas`, `recorder`, the cores | a process shell like the others: no `sim`, `bench`, `sapcope` |
| `bench.*` | `schemas`, `bench`, `sim`, the cores | a leaf: harnesses over cores and the simulated world |
| `sapcope.*` | everything | the CLI and the launcher wire sim, bench and the processes together |

Nothing outside `sapcope` (and the tests) imports `bench` or `sapcope`.

and two rules across the table:

- `zenoh` is imported only by the bus (`schemas.bus`) and the process shells (`edge_node.node`,
  `central_layer.node`, `app_layer.node`, `sim.world_node`, `recorder.*`, the `sapcope` CLI and
  its router / launcher processes);
- no production package (`schemas`, `edge_node`, `central_layer`, `app_layer`) imports one of our
  packages inside a function (such imports hide the direction of a dependency); the allow-list
  `FUNCTION_LEVEL_OK` names each exception and its reason.

Beside the static check, each real-mode process entry is imported in a fresh interpreter and its
`sys.modules` is listed: no `sim.` and no `bench.` module may be loaded (with the function-level
rule above, importing the shell's module is its whole import path).
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("schemas", "edge_node", "central_layer", "app_layer", "sim", "bench", "sapcope", "recorder")
PRODUCTION = ("schemas", "edge_node", "central_layer", "app_layer")
# The process shells of the three deployable processes (a core may not import them).
SHELLS = ("edge_node.node", "central_layer.node", "app_layer.node")
CORES = ("edge_node", "central_layer", "app_layer")
EVERYTHING = PACKAGES


@dataclass(frozen=True)
class Rule:
    """Modules matching `pattern` may import the modules matching `allow` and not `deny`."""

    pattern: str
    allow: tuple[str, ...]
    why: str
    deny: tuple[str, ...] = ()


# One table, module pattern -> may import (of ours). The most specific pattern matching an
# importer is its rule. A pattern matches a module equal to it or inside it.
RULES: tuple[Rule, ...] = (
    Rule("schemas", ("schemas",), "schemas/ imports nothing of ours"),
    Rule("edge_node", ("schemas", "edge_node"), "edge_node/ imports only schemas/"),
    Rule("central_layer.planning", ("schemas", "central_layer.planning"),
         "central_layer/planning/ imports only schemas/ and numerical libraries"),
    Rule("central_layer", ("schemas", "central_layer", "edge_node.pose", "edge_node.camera"),
         "central_layer/ imports schemas/ and the edge node's pure cores (edge_node.pose, edge_node.camera)"),
    Rule("app_layer", ("schemas", "app_layer"), "app_layer/ imports only schemas/"),
    Rule("sim", ("schemas", "sim") + CORES, "sim/ may import cores and schemas/ (no process shell, bench, sapcope)",
         deny=SHELLS),
    Rule("recorder", ("schemas", "recorder") + CORES,
         "recorder/ is a process shell: schemas/ and cores (no sim, bench, sapcope)", deny=SHELLS),
    Rule("bench", ("schemas", "bench", "sim") + CORES, "bench/ is a leaf: sim and cores (no sapcope, recorder)",
         deny=SHELLS),
    Rule("sapcope", EVERYTHING, "the sapcope CLI and launcher wire everything"),
)

ZENOH_OK = (
    "schemas.bus",        # the typed publisher / subscriber: the one place that touches Zenoh's API
    "edge_node.node",     # the process shells open their one session
    "central_layer.node",
    "app_layer.node",
    "sim.world_node",
    "recorder",           # record / replay / view / status are process shells of their own
    "sapcope",            # the CLI process: router, launcher, `config check` parses a Zenoh config with zenoh
)
ZENOH_WHY = "only the bus (schemas.bus) and the process shells import zenoh"

# Numerical libraries central_layer/planning/ may use (besides the standard library).
PLANNING_THIRD_PARTY = ("numpy", "scipy", "osqp", "numba")
PLANNING_WHY = "central_layer/planning/ imports only schemas/ and numerical libraries (numpy, scipy, osqp, numba)"

# (importer, imported) pairs allowed as function-level imports in a production package: only for a
# genuinely optional heavy dependency that a module of ours pulls in at import. None today: the
# optional packages (torch, onnxruntime, velodyne_decoder, pyserial) are imported lazily by the
# modules that need them, never by one of ours at module level.
FUNCTION_LEVEL_OK: dict[tuple[str, str], str] = {}
FUNCTION_LEVEL_WHY = ("a production package imports ours at module level only (a function-level import "
                      "hides the direction of a dependency)")


def matches(module: str, pattern: str) -> bool:
    return module == pattern or module.startswith(pattern + ".")


def rule_of(module: str, rules: tuple[Rule, ...] = RULES) -> Rule | None:
    """The most specific rule whose pattern matches `module` (None: not one of ours)."""
    hits = [r for r in rules if matches(module, r.pattern)]
    return max(hits, key=lambda r: len(r.pattern)) if hits else None


def allowed(importer: str, target: str, rules: tuple[Rule, ...] = RULES) -> Rule | None:
    """None if `importer` may import `target` (one of ours), else the rule it breaks."""
    rule = rule_of(importer, rules)
    if rule is None:
        return None
    ok = any(matches(target, a) for a in rule.allow) and not any(matches(target, d) for d in rule.deny)
    return None if ok else rule


@dataclass(frozen=True)
class Import:
    """One import statement's target: `module` imports `target` at `path:line`."""

    path: str
    line: int
    module: str
    target: str
    in_function: bool


@dataclass(frozen=True)
class Violation:
    path: str
    line: int
    module: str
    target: str
    rule: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.module} imports {self.target}: {self.rule}"


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_module(root: Path, dotted: str) -> bool:
    base = root.joinpath(*dotted.split("."))
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def _targets(root: Path, module: str, is_pkg: bool, node: ast.AST) -> list[str]:
    """The dotted modules an import node names (a `from m import x` names m.x when that is a module)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if isinstance(node, ast.ImportFrom):
        if node.level:
            base = module.split(".")
            base = base[: len(base) - node.level + (1 if is_pkg else 0)]
            mod = ".".join(base + ([node.module] if node.module else []))
        else:
            mod = node.module or ""
        subs = [f"{mod}.{a.name}" for a in node.names if _is_module(root, f"{mod}.{a.name}")]
        return subs if len(subs) == len(node.names) else [mod] + subs
    # importlib.import_module("literal")
    return [node.args[0].value]


def _is_import_module_call(node: ast.AST) -> bool:
    if not isinstance(node, ast.Call) or not node.args or not isinstance(node.args[0], ast.Constant):
        return False
    f = node.func
    name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
    return name == "import_module" and isinstance(node.args[0].value, str)


def imports_of(root: Path, path: Path) -> list[Import]:
    """Every import in one file, with whether it sits inside a function."""
    module = module_name(root, path)
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    rel = str(path.relative_to(root))
    out: list[Import] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inside = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, (ast.Import, ast.ImportFrom)) or _is_import_module_call(child):
                for t in _targets(root, module, path.name == "__init__.py", child):
                    out.append(Import(rel, child.lineno, module, t, in_function))
            visit(child, inside)

    visit(tree, False)
    return out


def check_imports(imports: list[Import], packages=PACKAGES, rules=RULES) -> list[Violation]:
    """The violations of the rules among `imports`."""
    stdlib = set(sys.stdlib_module_names) | {"__future__"}
    out: list[Violation] = []
    for im in imports:
        top = im.target.split(".")[0]
        if top in packages:
            broken = allowed(im.module, im.target, rules)
            if broken is not None:
                out.append(Violation(im.path, im.line, im.module, im.target, broken.why))
            if (im.in_function and im.module.split(".")[0] in PRODUCTION
                    and (im.module, im.target) not in FUNCTION_LEVEL_OK):
                out.append(Violation(im.path, im.line, im.module, im.target, "function-level: " + FUNCTION_LEVEL_WHY))
        elif top == "zenoh":
            if not any(matches(im.module, z) for z in ZENOH_OK):
                out.append(Violation(im.path, im.line, im.module, im.target, ZENOH_WHY))
        elif (matches(im.module, "central_layer.planning") and top not in stdlib
              and top not in PLANNING_THIRD_PARTY):
            out.append(Violation(im.path, im.line, im.module, im.target, PLANNING_WHY))
    return out


def check_tree(root: Path, packages=PACKAGES) -> list[Violation]:
    """All violations in the source tree under `root` (the packages' every `.py`)."""
    imports: list[Import] = []
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            imports.extend(imports_of(root, path))
    return check_imports(imports, packages)


def _report(violations: list[Violation]) -> str:
    return f"{len(violations)} import(s) break the house's dependency rules:\n" + "\n".join(map(str, violations))


def test_source_tree_follows_the_import_rules():
    violations = check_tree(ROOT)
    assert not violations, _report(violations)


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(text))


# A small tree that follows every rule: the checker must find nothing in it.
_CLEAN = {
    "schemas/__init__.py": "",
    "schemas/geometry.py": "import numpy as np\n",
    "schemas/bus.py": "import zenoh\nfrom schemas import geometry\n",
    "edge_node/__init__.py": "",
    "edge_node/pose/__init__.py": "",
    "edge_node/pose/mle.py": "from schemas.geometry import np\n",
    "edge_node/node.py": "import zenoh\nfrom edge_node.pose import mle\n",
    "central_layer/__init__.py": "",
    "central_layer/fusion.py": "from edge_node.pose import mle\nfrom . import tracker\n",
    "central_layer/tracker.py": "import math\n",
    "central_layer/planning/__init__.py": "",
    "central_layer/planning/mpc.py": "import osqp\nimport scipy.sparse\nfrom schemas import geometry\n",
    "sim/__init__.py": "",
    "sim/world.py": "from central_layer import fusion\n",
    "bench/__init__.py": "",
    "bench/run.py": "import sim.world\n\ndef main():\n    from central_layer import tracker\n",
    "sapcope/__init__.py": "",
    "sapcope/cli.py": "import importlib\n\ndef main():\n    importlib.import_module('bench.run')\n",
    "recorder/__init__.py": "",
    "recorder/track.py": "import zenoh\nfrom central_layer import tracker\n",
}


def test_checker_finds_nothing_in_a_clean_tree(tmp_path):
    _write(tmp_path, _CLEAN)
    assert check_tree(tmp_path) == []


@pytest.mark.parametrize("rel, text, line, target, rule_word", [
    ("schemas/codec.py", "from central_layer import tracker\n", 1, "central_layer.tracker", "schemas/ imports nothing"),
    ("edge_node/sources.py", "import sim.world\n", 1, "sim.world", "edge_node/ imports only"),
    ("central_layer/planning/sfm.py", "from sim import world\n", 1, "sim.world", "planning/ imports only"),
    ("central_layer/planning/viz.py", "import matplotlib.pyplot\n", 1, "matplotlib.pyplot", "numerical libraries"),
    ("central_layer/node2.py", "from edge_node import node\n", 1, "edge_node.node", "pure cores"),
    ("sim/lidar.py", "import edge_node.node\n", 1, "edge_node.node", "no process shell"),
    ("app_layer/drivers.py", "def make():\n    from sim import world\n", 2, "sim.world", "app_layer/ imports only"),
    ("central_layer/coverage.py", "def f():\n    from edge_node.pose import mle\n", 2, "edge_node.pose.mle",
     "function-level"),
    ("central_layer/ekf.py", "import zenoh\n", 1, "zenoh", "only the bus"),
    ("edge_node/warm.py", "import sapcope.cli\n", 1, "sapcope.cli", "edge_node/ imports only"),
    ("sim/noise.py", "from recorder import track\n", 1, "recorder.track", "sim/ may import cores"),
    ("recorder/track2.py", "from bench.run import main\n", 1, "bench.run", "recorder/ is a process shell"),
    ("edge_node/node3.py", "import importlib\nimportlib.import_module('sapcope.cli')\n", 2, "sapcope.cli",
     "edge_node/ imports only"),
])
def test_checker_fails_when_a_forbidden_import_is_added(tmp_path, rel, text, line, target, rule_word):
    _write(tmp_path, _CLEAN | {"app_layer/__init__.py": "", rel: text})
    violations = check_tree(tmp_path)
    assert violations, f"the checker missed {rel} importing {target}"
    v = violations[0]
    assert (v.path, v.line, v.target) == (rel, line, target) and rule_word in v.rule, _report(violations)
    assert str(v).startswith(f"{rel}:{line}: "), str(v)


# The real-mode process entries: the CLI the systemd units run, and each process shell.
ENTRIES = ("sapcope.cli", "edge_node.node", "central_layer.node", "app_layer.node")


def import_closure(root: Path, entry: str, packages=PACKAGES) -> dict[str, str]:
    """Every module of ours that `entry` can load, following module- and function-level imports
    (and the packages above each module): {module: the module that imports it first}."""
    graph: dict[str, set[str]] = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            for im in imports_of(root, path):
                if im.target.split(".")[0] in packages:
                    parts = im.target.split(".")
                    graph.setdefault(im.module, set()).update(
                        ".".join(parts[:k]) for k in range(1, len(parts) + 1) if _is_module(root, ".".join(parts[:k])))
    seen, todo = {entry: ""}, [entry]
    while todo:
        m = todo.pop()
        for t in sorted(graph.get(m, ())):
            if t not in seen:
                seen[t] = m
                todo.append(t)
    return seen


@pytest.mark.parametrize("entry", ENTRIES)
def test_process_entry_can_reach_no_simulator_and_no_benchmark(entry):
    """Statically, with the imports inside functions too (the ones a start-up runs): no path from a
    real-mode entry to `sim` or `bench`."""
    seen = import_closure(ROOT, entry)

    def path(m: str) -> str:
        chain = [m]
        while seen[chain[-1]]:
            chain.append(seen[chain[-1]])
        return " -> ".join(reversed(chain))

    bad = sorted(m for m in seen if m.split(".")[0] in ("sim", "bench"))
    assert not bad, f"{entry} can load {len(bad)} sim/bench module(s):\n" + "\n".join(path(m) for m in bad)


@pytest.mark.parametrize("entry", ENTRIES)
def test_process_entry_loads_no_simulator_and_no_benchmark(entry):
    code = (
        "import importlib, json, sys\n"
        f"importlib.import_module({entry!r})\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in ('sim', 'bench'))))\n"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=300, check=True)
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    assert loaded == [], f"importing {entry} loads {loaded}"
