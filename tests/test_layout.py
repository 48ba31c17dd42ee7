"""The layout shows the architecture (docs/architecture.md, "Layers"): every import goes
down the layers, Zenoh is imported in one module, nothing imports in a circle, and a
regular install works beside a foreign top-level ``launch`` package (ROS 2 ships one)."""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: Where each installed package's files live (pyproject.toml's package-dir).
PACKAGE_DIRS = {"swarm": ROOT / "swarm", "swarm.agents": ROOT / "agents",
                "swarm.observer": ROOT / "observer", "swarm.launch": ROOT / "launch"}

#: The layers, bottom up, and what each may import of the project besides itself.
ALLOWED = {
    "swarm.core": set(),
    "swarm.wire": set(),
    "swarm.mission": {"swarm.core", "swarm.wire"},
    "swarm.nodes": {"swarm.core", "swarm.wire", "swarm.mission"},
    "swarm.net": {"swarm.wire", "swarm.nodes"},
    "swarm.log": {"swarm.core", "swarm.wire"},
    "swarm.sim": {"swarm.core", "swarm.wire", "swarm.mission", "swarm.nodes", "swarm.net",
                  "swarm.log"},
    "swarm.agents": {"swarm.core", "swarm.wire", "swarm.mission", "swarm.nodes", "swarm.net"},
    "swarm.observer": {"swarm.core", "swarm.wire", "swarm.mission", "swarm.nodes",
                       "swarm.net", "swarm.log"},
    "swarm.launch": {"swarm", "swarm.core", "swarm.wire", "swarm.mission", "swarm.nodes",
                     "swarm.net", "swarm.log", "swarm.sim", "swarm.agents", "swarm.observer",
                     "swarm.examples"},
}
ZENOH_MODULE = "swarm.net.zenoh_bus"


def _modules() -> dict[str, Path]:
    out = {}
    for pkg, folder in PACKAGE_DIRS.items():
        for f in folder.rglob("*.py"):
            rel = f.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            name = ".".join([pkg, *parts])
            if pkg == "swarm" and parts and parts[0] in ("agents", "observer", "launch"):
                continue
            out[name] = f
    return out


def _imports(path: Path, module: str) -> set[str]:
    """Every module a file imports, at any depth of its code (lazy imports count)."""
    tree = ast.parse(path.read_text())
    out = set()
    pkg = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(pkg.split(".")[: len(pkg.split(".")) - node.level + 1] +
                                ([base] if base else []))
            out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names}
    return out


def _layer(module: str) -> str | None:
    for layer in sorted(ALLOWED, key=len, reverse=True):
        if module == layer or module.startswith(layer + "."):
            return layer
    return None


MODULES = _modules()


def _project_imports(module: str) -> set[str]:
    return {m for m in _imports(MODULES[module], module) if m in MODULES}


def test_every_import_goes_down_the_layers():
    bad = []
    for module in sorted(MODULES):
        layer = _layer(module)
        if layer is None:  # the package root and __main__: the public API and the CLI
            continue
        for dep in _project_imports(module):
            dl = _layer(dep) or dep
            if dl != layer and dl not in ALLOWED[layer]:
                bad.append(f"{module} imports {dep}")
    assert not bad, "\n".join(bad)


def test_zenoh_is_imported_by_the_network_module_alone():
    users = sorted(m for m in MODULES
                   if any(i == "zenoh" or i.startswith("zenoh.") for i in
                          _imports(MODULES[m], m)))
    assert users == [ZENOH_MODULE]


def test_the_foxglove_server_is_imported_by_the_live_view_module_alone():
    """The WebSocket server is network I/O, in the transport layer (swarm.net), like
    Zenoh: nothing else opens sockets to viewers."""
    users = sorted(m for m in MODULES
                   if any(i == "foxglove" or i.startswith("foxglove.") for i in
                          _imports(MODULES[m], m)))
    assert users == ["swarm.net.foxglove_ws"]


def test_nothing_imports_in_a_circle():
    graph = {m: _project_imports(m) for m in MODULES}
    # a package's __init__ and its modules are one thing to Python when the __init__
    # only re-exports; an edge module -> its own package root is no cycle of design
    for m, deps in graph.items():
        graph[m] = {d for d in deps if not m.startswith(d + ".")}
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not cycles, cycles


@pytest.fixture(scope="module")
def regular_install(tmp_path_factory):
    """The project installed as a user would (a built wheel, not editable) into a folder
    of its own, and a foreign top-level ``launch`` package ahead of it on the path."""
    base = tmp_path_factory.mktemp("install")
    target, dummy = base / "site", base / "dummy"
    (dummy / "launch").mkdir(parents=True)
    (dummy / "launch" / "__init__.py").write_text("raise ImportError('not our launch')\n")
    for name in ("agents", "observer"):
        (dummy / name).mkdir()
        (dummy / name / "__init__.py").write_text("raise ImportError('not ours')\n")
    # from a copy of the tracked files: a build writes build/ into the tree it builds
    src = base / "src"
    try:
        files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                               check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: the source tree
        skip = {".git", ".venv", "build", "runs", ".pytest_cache"}
        files = [str(f.relative_to(ROOT)) for f in ROOT.rglob("*")
                 if f.is_file() and not skip & set(f.relative_to(ROOT).parts)]
    for f in files:
        if (ROOT / f).is_file():
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, src / f)
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target",
                    str(target), str(src)], check=True, capture_output=True, timeout=600)
    env = dict(os.environ, PYTHONPATH=f"{dummy}{os.pathsep}{target}")
    return base, target, env


def _swarm(regular_install, *args: str, timeout: float = 300.0):
    base, target, env = regular_install
    return subprocess.run([sys.executable, "-m", "swarm", *args], cwd=base, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_an_installed_swarm_runs_beside_a_foreign_launch_package(regular_install):
    base, target, _ = regular_install
    r = _swarm(regular_install, "--version")
    assert r.returncode == 0 and r.stdout.startswith("swarm "), r.stderr
    # the code that runs is the installed copy, not this checkout
    r = _swarm(regular_install, "sim", "paper-4-robots", "-q", "--json", "s.json",
               "--record", "run.mcap")
    assert r.returncode == 0, r.stderr[-2000:]
    assert (base / "s.json").exists()
    r = _swarm(regular_install, "analyze", "run.mcap", "-q", "--json", "a.json")
    assert r.returncode == 0, r.stderr[-2000:]
    r = subprocess.run([sys.executable, "-c", "import swarm, swarm.launch.cli; "
                        "print(swarm.__file__)"], cwd=base, env=regular_install[2],
                       capture_output=True, text=True)
    assert r.stdout.strip().startswith(str(target)), r.stdout + r.stderr


@pytest.mark.slow
@pytest.mark.parametrize("command", ["sim", "launch", "hub", "agent", "observer", "supervisor",
                                     "plan", "record", "replay", "analyze", "recover",
                                     "export"])
def test_every_command_of_an_installed_swarm_answers(regular_install, command):
    r = _swarm(regular_install, command, "--help", timeout=60)
    assert r.returncode == 0 and "usage: swarm" in r.stdout, r.stderr


@pytest.mark.slow
def test_an_installed_swarm_finds_its_example_scenarios(regular_install):
    r = _swarm(regular_install, "plan", "plan-corridor-7", "--json", "plan.json")
    assert r.returncode == 0, r.stderr[-2000:]


def test_swarm_auction_is_the_function_however_it_is_imported():
    import swarm
    from swarm import auction
    from swarm.mission.auction import auction as the_function

    assert auction is swarm.auction is the_function and callable(auction)
    # the installed distribution's version (the fallback of an uninstalled tree is
    # 0.0.0+unknown): the one pyproject.toml gives
    import tomllib

    from helpers_proc import ROOT

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert swarm.__version__ == project["version"]
