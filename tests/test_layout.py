"""The layering of the packages, and a plant as its folders (DESIGN: "The layout").

Imports are read from the source (AST), so the test sees every import, also the
lazy ones inside functions; imports under ``if TYPE_CHECKING:`` are annotations
only and do not count.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from can_bridge.machines import machines, mapping_file, protocol_file
from controller.app import control_plants
from hilcan.scenario import list_scenarios, load_scenario
from plant_fmu import PLANTS

ROOT = Path(__file__).parent.parent
COMPONENTS = ("can_bridge", "controller", "plant_fmu", "vcan_setup")

#: Imports the layering forbids that are still there, each with why; the test fails when
#: one goes away (strike it here) as when a new one appears.
KNOWN_VIOLATIONS: dict[tuple[str, str], str] = {}

#: The bridge side's modules: the controller imports none of them, not even through a
#: module both sides use (the fault wrappers are can_bridge.busfaults, the node skeleton
#: can_bridge.skeleton, the sections both nodes read can_bridge.sections and .faultspec).
BRIDGE_SIDE = (
    "can_bridge.node",
    "can_bridge.scenario",
    "can_bridge.faults",
    "can_bridge.rogue",
    "can_bridge.runner",
    "can_bridge.mapping",
)


#: What components may import from hilcan/: the error types and the version (``import
#: hilcan`` gives the version too, and the folder of the shipped scenarios).
_HILCAN_ALLOWED = ("hilcan", "hilcan.errors", "hilcan.__version__")


def _imports(path: Path) -> set[str]:
    """Modules imported by ``path``, but those only for type checking."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    out: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
            if node.module == "hilcan":  # `from hilcan import X`: X is what is used
                out |= {f"hilcan.{a.name}" for a in node.names}
    return out


def _sources(package: str) -> list[Path]:
    return sorted(p for p in (ROOT / package).rglob("*.py") if "_build" not in p.parts)


def _violations() -> dict[tuple[str, str], str]:
    found: dict[tuple[str, str], str] = {}
    for package in COMPONENTS:
        for path in _sources(package):
            rel = path.relative_to(ROOT).as_posix()
            for module in _imports(path):
                top = module.split(".")[0]
                if top == "hilcan" and module not in _HILCAN_ALLOWED:
                    found[(rel, module)] = "components import only errors and the version"
                if package == "can_bridge" and top == "controller":
                    found[(rel, module)] = "can_bridge never imports controller"
                if package == "controller" and top == "plant_fmu":
                    found[(rel, module)] = "controller never imports plant_fmu"
                if package == "controller" and module in BRIDGE_SIDE:
                    found[(rel, module)] = "controller knows the bus and the protocol only"
                if package == "plant_fmu" and top in ("can_bridge", "controller"):
                    found[(rel, module)] = "plant_fmu imports neither"
    return found


def test_the_layering_holds_but_for_the_listed_exceptions() -> None:
    found = _violations()
    new = {k: v for k, v in found.items() if k not in KNOWN_VIOLATIONS}
    gone = [k for k in KNOWN_VIOLATIONS if k not in found]
    assert not new, f"imports that break the layering: {new}"
    assert not gone, f"fixed, strike them from KNOWN_VIOLATIONS: {gone}"


def _module_file(module: str) -> Path | None:
    """The source file of one of our modules, or None (a third-party module)."""
    base = ROOT.joinpath(*module.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def test_the_controller_reaches_no_bridge_module_through_a_shared_one() -> None:
    """Every module the controller imports, and every one those import (lazily too), is
    neither plant_fmu nor the bridge side's: what both sides use stays neutral."""
    todo = [
        (module, path.relative_to(ROOT).as_posix())
        for path in _sources("controller")
        for module in _imports(path)
    ]
    seen: set[str] = set()
    while todo:
        module, via = todo.pop()
        top = module.split(".")[0]
        if module in seen or top not in (*COMPONENTS, "hilcan"):
            continue
        seen.add(module)
        assert top != "plant_fmu", f"the controller reaches {module} (through {via})"
        assert module not in BRIDGE_SIDE, f"the controller reaches {module} (through {via})"
        path = _module_file(module)
        if path is not None and top != "hilcan":  # hilcan.errors: the error types only
            todo += [(m, path.relative_to(ROOT).as_posix()) for m in _imports(path)]


def test_the_layering_check_sees_a_violation(tmp_path: Path) -> None:
    """The AST reader finds a lazy import and ignores a TYPE_CHECKING one."""
    src = tmp_path / "m.py"
    src.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    import plant_fmu\n"
        "def f():\n    from controller.app import make_app\n"
        "from hilcan import launcher\n"
    )
    found = _imports(src)
    assert "controller.app" in found
    assert "hilcan.launcher" in found
    assert "plant_fmu" not in found


@pytest.mark.parametrize("plant", PLANTS)
def test_a_plant_is_its_folders(plant: str) -> None:
    assert (ROOT / "plant_fmu" / plant / "plant.toml").is_file()
    assert (ROOT / "plant_fmu" / plant / "README.md").is_file()
    assert protocol_file(plant).is_file()
    assert mapping_file(plant).is_file()
    assert plant in machines()
    assert plant in control_plants()
    assert (ROOT / "controller" / "plants" / f"{plant}.py").is_file()
    assert any(load_scenario(s).run.plant == plant for s in list_scenarios())


def test_no_other_source_names_a_plant() -> None:
    """A new plant touches its folders and its scenarios, nothing else: no other source
    file names a plant but the default one (``stick_cylinder``, the default of ``[run]
    plant`` and of the tools that take a DBC)."""
    own = {"controller/plants", "plant_fmu", "can_bridge/machines", "tests", "bench"}
    for package in ("can_bridge", "controller", "plant_fmu", "hilcan", "vcan_setup"):
        for path in _sources(package):
            rel = path.relative_to(ROOT).as_posix()
            if any(rel.startswith(f"{o}/") for o in own):
                continue
            text = path.read_text(encoding="utf-8")
            for plant in PLANTS:
                if plant != "stick_cylinder":
                    assert plant not in text, f"{rel} names the plant {plant!r}"
