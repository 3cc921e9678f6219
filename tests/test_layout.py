"""The package's import graph: no module reaches itself through imports (lazy ones included),
and the simulator-only entry points load no robot code."""

from __future__ import annotations

import ast
import os
import pathlib
import subprocess
import sys

import ipk_jax

PACKAGE = pathlib.Path(ipk_jax.__file__).parent


def module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the ipk_jax modules it imports anywhere in its body (package __init__ files,
    which hold only docstrings, are left out as targets)."""
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found = [f"{node.module}.{alias.name}" for alias in node.names]
                found = [f if f in modules else node.module for f in found]
            else:
                continue
            targets.update(f for f in found if f in modules and modules[f].name != "__init__.py")
        graph[name] = targets - {name}
    return graph


def cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of `graph`, or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node):
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        state[node] = 2
        path.pop()
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_import_graph_has_no_cycle():
    graph = import_graph()
    # imports inside functions count
    assert "ipk_jax.runs" in graph and "ipk_jax.robot.session" in graph["ipk_jax.runs"]
    assert cycle(graph) is None, " -> ".join(cycle(graph))


def test_cycle_finds_a_cycle():
    assert cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert cycle({"a": {"b"}, "b": set()}) is None


def test_the_sweep_loads_no_robot_code():
    code = (
        "import sys, ipk_jax.sweep, ipk_jax.commands, ipk_jax.loops.sim, ipk_jax.loops.host, ipk_jax.agents.registry; "
        "print(sorted(m for m in sys.modules if m.startswith('ipk_jax.robot')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300)
    assert out.stdout.strip() == "[]"


THIRD_PARTY = [
    "jax",
    "flax",
    "optax",
    "distrax",
    "orbax.checkpoint",
    "gymnasium",
    "mujoco",
    "mujoco.mjx",
    "cv2",
    "tensorboardX",
    "matplotlib",
]


def test_importing_the_modules_changes_nothing():
    """No import-time side effects: XLA's flags are set by each entry point's main, not on import,
    and no module starts JAX's backend."""
    modules = [
        f"ipk_jax.{p.relative_to(PACKAGE).with_suffix('').as_posix().replace('/', '.')}"
        for p in sorted(PACKAGE.rglob("*.py"))
        if p.name != "__init__.py" and p.name != "__main__.py"
    ]
    code = (
        "import importlib, os, sys\n"
        # the dependencies' own changes (TF_CPP_MIN_LOG_LEVEL, PYGAME_HIDE_SUPPORT_PROMPT, ...) come first
        f"for m in {THIRD_PARTY!r}: importlib.import_module(m)\n"
        "before = dict(os.environ)\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        "import jax._src.xla_bridge as xb\n"
        "changed = sorted(k for k in set(os.environ) | set(before) if os.environ.get(k) != before.get(k))\n"
        "print(changed, bool(xb._backends))"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split("\n")[-2] == "[] False", out.stdout
