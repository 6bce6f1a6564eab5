"""The layer contract, checked on the source: who may import whom, and no import cycles.

Every `import` and `from ... import` in the project's modules counts, also those inside
functions (a deferred import is still a dependency). The rules (docs/design.md):

* the leaves `wmr_cosim.errors` and `wmr_cosim.timebase` import nothing of the project;
* `plant_fmus`, `controller` and `bus` import none of each other and nothing of `cosim`
  (only themselves and the leaves); `lsbus_fmus` (the LS-BUS FMUs) only itself,
  `plant_fmus.build` (the FMU build helpers) and the leaves;
* `cosim.records` (trace, sampler, metrics, recorder, plots, run directory) never imports
  an engine, a clock, the assembly, or the orchestration above them;
* `cosim.parts` (scenario -> numbers) imports only `bus`, the leaves, the scenario and its faults;
* no module imports the tests' Python oracles (tests/oracles);
* `cosim.step` (the compiled step) never imports the real-time processes (`cosim.hil`) or the
  studies (`cosim.studies`), and `cosim.hil` never imports the studies;
* nothing imports the CLI;
* the module graph has no cycles.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"wmr_cosim": ROOT / "wmr_cosim", "wmr_cosim.plant_fmus": ROOT / "plant_fmus",
           "wmr_cosim.controller": ROOT / "controller", "wmr_cosim.bus": ROOT / "bus",
           "wmr_cosim.cosim": ROOT / "cosim", "wmr_cosim.lsbus_fmus": ROOT / "lsbus_fmus"}
LEAVES = {"wmr_cosim.errors", "wmr_cosim.timebase"}
ABOVE_RECORDS = {"assembly", "parts", "run", "checkpoint", "cli", "faults", "scenario",
                 "step", "hil", "studies"}  # the compiled step, the real-time processes, the studies: packages


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg, folder in FOLDERS.items():
        for f in folder.rglob("*.py"):
            rel = f.relative_to(folder).with_suffix("")
            parts = list(rel.parts)
            if pkg == "wmr_cosim" and len(parts) > 1:
                continue
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join([pkg, *parts])] = f
    return mods


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES.get(name, Path()).name == "__init__.py"


def _imports(name: str, path: Path) -> set[str]:
    """Project modules `name` imports (a `from X import y` of a submodule y counts as X.y)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    base = name if _is_package(name) else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [(a.name, None) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = base.split(".")
                up = parts[:len(parts) - (node.level - 1)]
                mod = ".".join(up + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [(mod, a.name) for a in node.names]
        else:
            continue
        for mod, attr in targets:
            if attr is not None and f"{mod}.{attr}" in MODULES:
                out.add(f"{mod}.{attr}")
            elif mod in MODULES:
                out.add(mod)
            elif mod.startswith("wmr_cosim"):
                raise AssertionError(f"{name} imports {mod}, which is not a module of the project")
    out.discard(name)
    return out


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def _layer(mod: str) -> str:
    parts = mod.split(".")
    if mod in LEAVES or mod == "wmr_cosim":
        return "leaf"
    return parts[1]


def test_the_modules_are_found():
    assert {"wmr_cosim.cosim.step.lockstep", "wmr_cosim.cosim.step.node", "wmr_cosim.cosim.step.bridge",
            "wmr_cosim.cosim.assembly", "wmr_cosim.cosim.parts", "wmr_cosim.cosim.hil.engine",
            "wmr_cosim.cosim.hil.wallclock", "wmr_cosim.cosim.records.rundir", "wmr_cosim.bus.fec",
            "wmr_cosim.controller.telemetry", "wmr_cosim.errors", "wmr_cosim.timebase",
            "wmr_cosim.cosim.hil.realtime", "wmr_cosim.cosim.studies.sweep",
            "wmr_cosim.bus.compiled.frames"} <= set(MODULES)
    # the Python twins of the compiled code live in tests/oracles only
    assert not {"wmr_cosim.cosim.engine", "wmr_cosim.cosim.clocks", "wmr_cosim.cosim.node",
                "wmr_cosim.cosim.bridge", "wmr_cosim.bus.network"} & set(MODULES)
    # the parser sees relative, absolute and deferred imports
    assert "wmr_cosim.cosim.hil.wallclock" in GRAPH["wmr_cosim.cosim.hil.plant"]
    assert "wmr_cosim.errors" in GRAPH["wmr_cosim.cosim.scenario_fields"]
    assert "wmr_cosim.controller.fast" in GRAPH["wmr_cosim.controller.adaptive"]  # deferred (numba)


def test_nothing_of_the_project_imports_the_test_oracles():
    """tests/oracles (the Python twins of the compiled code) are for the tests: no module of the
    package imports them (they are not installed)."""
    bad = []
    for name, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            mods = ([a.name for a in node.names] if isinstance(node, ast.Import)
                    else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            bad += [(name, m) for m in mods if m.split(".")[0] in ("oracles", "tests", "conftest")]
    assert bad == []


def test_the_parts_import_nothing_that_runs():
    """cosim.parts (scenario -> numbers) is below the compiled step, the assembly and the processes."""
    allowed = {"wmr_cosim.cosim.faults", "wmr_cosim.cosim.scenario"}
    bad = {d for d in GRAPH["wmr_cosim.cosim.parts"] if _layer(d) not in ("bus", "leaf") and d not in allowed}
    assert not bad, sorted(bad)


@pytest.mark.parametrize("lower", ["plant_fmus", "controller", "bus"])
def test_lower_packages_import_only_themselves_and_the_leaves(lower):
    bad = {(m, d) for m, deps in GRAPH.items() if _layer(m) == lower for d in deps
           if _layer(d) not in (lower, "leaf")}
    assert not bad, sorted(bad)


def test_the_lsbus_fmus_import_only_themselves_the_plant_build_and_the_leaves():
    """lsbus_fmus (the LS-BUS FMUs in C) reuse plant_fmus.build's helpers and nothing else."""
    bad = {(m, d) for m, deps in GRAPH.items() if _layer(m) == "lsbus_fmus" for d in deps
           if _layer(d) not in ("lsbus_fmus", "leaf") and d != "wmr_cosim.plant_fmus.build"}
    assert not bad, sorted(bad)
    assert "wmr_cosim.plant_fmus.build" in GRAPH["wmr_cosim.lsbus_fmus.build"]


def test_leaves_import_nothing_of_the_project():
    assert {m: GRAPH[m] for m in LEAVES} == {m: set() for m in LEAVES}


def test_records_never_import_an_engine_or_what_sits_above():
    bad = {(m, d) for m, deps in GRAPH.items() if m.startswith("wmr_cosim.cosim.records") for d in deps
           if d.startswith("wmr_cosim.cosim.") and not d.startswith("wmr_cosim.cosim.records")
           and d.split(".")[2] in ABOVE_RECORDS}
    assert not bad, sorted(bad)


@pytest.mark.parametrize("pkg, above", [("step", ("hil", "studies")), ("hil", ("studies",))])
def test_the_step_and_the_hil_processes_do_not_import_what_sits_above(pkg, above):
    bad = {(m, d) for m, deps in GRAPH.items() if m.startswith(f"wmr_cosim.cosim.{pkg}") for d in deps
           if any(d.startswith(f"wmr_cosim.cosim.{a}") for a in above)}
    assert not bad, sorted(bad)


def test_nothing_imports_the_cli():
    assert [m for m, deps in GRAPH.items() if "wmr_cosim.cosim.cli" in deps] == []


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    assert _cycles(GRAPH) == []


def test_the_cycle_finder_finds_cycles():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_only_wmr_cosim_is_installed(tmp_path):
    """A wheel of the project holds one top-level package, wmr_cosim (with the DBC, the FMU's
    C sources and model description as package data), and one console script."""
    import subprocess
    import sys
    import zipfile
    from importlib.metadata import version

    isolation = [] if int(version("setuptools").split(".")[0]) >= 77 else None
    cmd = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path), str(ROOT)]
    if isolation is not None:
        cmd.insert(4, "--no-build-isolation")  # the venv's setuptools is recent enough: no download
    subprocess.run(cmd, check=True, capture_output=True, timeout=300)
    (whl,) = tmp_path.glob("wmr_cosim-*.whl")
    names = zipfile.ZipFile(whl).namelist()
    assert {n.split("/")[0] for n in names} == {"wmr_cosim", whl.name.split("-py")[0] + ".dist-info"}
    for data in ("wmr_cosim/bus/wmr.dbc", "wmr_cosim/plant_fmus/modelDescription.xml",
                 "wmr_cosim/plant_fmus/c/model.c", "wmr_cosim/plant_fmus/c/fmi2.c",
                 "wmr_cosim/lsbus_fmus/c/canbus.c", "wmr_cosim/lsbus_fmus/c/lsbus_can.h"):
        assert data in names
    dist_info = whl.name.split("-py")[0] + ".dist-info"
    ep = zipfile.ZipFile(whl).read(f"{dist_info}/entry_points.txt").decode()
    assert "[console_scripts]" in ep and "wmr-cosim = wmr_cosim.cosim.cli:entry" in ep
