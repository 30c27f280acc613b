"""The dependency rules of DESIGN.md section 2, enforced by walking every import.

Every ``import`` and ``from ... import`` in every module of the five packages counts,
including the ones inside functions and under ``TYPE_CHECKING`` (a lazy import is still a
dependency)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("harvester", "states", "drivers", "sim_drivers", "calibration")

#: Layer -> the project packages it must never import (prefix match on dotted names).
FORBIDDEN: dict[str, tuple[str, ...]] = {
    # the core: config, geometry, perception, planning, motion, hardware, records, stages
    "core": ("harvester.app", "states", "drivers", "sim_drivers", "calibration"),
    "calibration": ("harvester.app", "states", "drivers", "sim_drivers"),
    "states": ("harvester.app", "drivers", "sim_drivers", "calibration"),
    "drivers": ("harvester.app", "states", "sim_drivers", "calibration"),
    "sim_drivers": ("harvester.app", "states", "calibration"),
    "app": (),
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def layer_of(module: str) -> str:
    if module == "harvester.app" or module.startswith("harvester.app."):
        return "app"
    top = module.split(".")[0]
    return "core" if top == "harvester" else top


def imports_of(path: Path) -> set[str]:
    """Every module ``path`` imports (absolute dotted names, relative ones resolved)."""
    package = module_name(path)
    if path.name != "__init__.py":
        package = package.rpartition(".")[0]
    return imports_in(path.read_text(encoding="utf-8"), package)


def imports_in(source: str, package: str) -> set[str]:
    """Every module ``source`` (a module of ``package``) imports."""
    tree = ast.parse(source)
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            found.add(prefix)
            # ``from harvester import app`` imports the module harvester.app
            found.update(f"{prefix}.{alias.name}" for alias in node.names)
    return found


def _forbidden(name: str, banned: tuple[str, ...]) -> str | None:
    for b in banned:
        if name == b or name.startswith(b + "."):
            return b
    return None


def project_modules() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def violations_of(mod: str, names: set[str]) -> list[str]:
    layer = layer_of(mod)
    return [f"{mod} ({layer}) imports {n}" for n in sorted(names)
            if _forbidden(n, FORBIDDEN[layer]) is not None]


def violations() -> list[str]:
    return [v for path in project_modules()
            for v in violations_of(module_name(path), imports_of(path))]


def test_every_package_is_walked() -> None:
    mods = {module_name(p) for p in project_modules()}
    for must in ("harvester.config", "harvester.app.compose", "states.machine",
                 "drivers.backend", "sim_drivers.hil", "calibration.routine",
                 "harvester.errors", "harvester.stages"):
        assert must in mods


def test_layers_import_only_what_design_section_2_allows() -> None:
    assert violations() == []


def test_errors_module_imports_nothing_of_the_project() -> None:
    names = imports_of(ROOT / "harvester" / "errors.py")
    assert not [n for n in names if n.split(".")[0] in PACKAGES]


def test_only_the_app_composes_states_drivers_and_the_simulator() -> None:
    composers = set()
    for path in project_modules():
        names = imports_of(path)
        tops = {n.split(".")[0] for n in names}
        if "states" in tops and ("drivers" in tops or "sim_drivers" in tops):
            composers.add(layer_of(module_name(path)))
    assert composers <= {"app"}


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("import sim_drivers.robot\n", "sim_drivers.robot"),
        ("from harvester import app\n", "harvester.app"),
        ("from ..app import compose\n", "harvester.app.compose"),
        ("def f():\n    from states.machine import mermaid\n", "states.machine"),
    ],
)
def test_the_walker_sees_every_kind_of_import(source: str, expected: str) -> None:
    names = imports_in(source, "harvester.motion")
    assert expected in names
    assert violations_of("harvester.motion.probe", names)
    assert not violations_of("harvester.app.probe", names)
