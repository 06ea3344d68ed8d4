"""What a plain ``pip install .`` (a wheel) ships: every package and subpackage, every data
file. pyproject.toml finds the packages and names the data files by glob; these tests hold
that each ``.py`` file of the checkout is in a package the configuration finds and that each
other file is matched by a package-data glob, so that a new subfolder, or a file moved into
one, that the wheel would leave out fails here (the built wheel itself is checked by
``.ci/check_dist.py`` in CI)."""

from __future__ import annotations

import fnmatch
import glob
import os
import subprocess
import tomllib
from pathlib import Path

import pytest

from plant_fmu import build as fmu_build

ROOT = Path(__file__).parent.parent
SETUPTOOLS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
FIND = SETUPTOOLS["packages"]["find"]
TOP_LEVEL = sorted(p.rstrip("*") for p in FIND["include"])


def _checkout_files() -> list[Path]:
    """Every file under the top-level packages that git tracks or would track."""
    proc = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z", "--", *TOP_LEVEL],
        cwd=ROOT,
        capture_output=True,
        check=True,
    )
    names = [n for n in proc.stdout.decode().split("\0") if n]
    return sorted(ROOT / n for n in names if (ROOT / n).is_file())


def _packages() -> set[str]:
    """The packages setuptools finds with pyproject's [tool.setuptools.packages.find]."""
    from setuptools.discovery import PEP420PackageFinder

    where = ROOT / FIND.get("where", ["."])[0]
    return set(
        PEP420PackageFinder.find(str(where), include=FIND["include"], exclude=FIND["exclude"])
    )


def _package_data(packages: set[str], root: Path = ROOT) -> set[Path]:
    """The data files [tool.setuptools.package-data] ships, globbed as setuptools' build_py
    globs them (``**`` recursive, from each package's folder under ``root``)."""
    data = SETUPTOOLS["package-data"]
    out: set[Path] = set()
    for package in packages:
        folder = root / package.replace(".", "/")
        for pattern in [*data.get("*", []), *data.get(package, [])]:
            for match in glob.glob(os.path.join(folder, pattern), recursive=True):
                if Path(match).is_file():
                    out.add(Path(match).resolve())
    return out


def test_the_configuration_finds_the_packages_and_no_tests() -> None:
    packages = _packages()
    for name in [
        "hilcan",
        "hilcan.commands",
        "can_bridge",
        "can_bridge.protocol",
        "can_bridge.trace",
        "controller",
        "plant_fmu",
        "vcan_setup",
        "bench",
    ]:
        assert name in packages, name
    assert not [p for p in packages if p.split(".")[0] == "tests"]
    assert not [p for p in packages if "__pycache__" in p or p.startswith("plant_fmu._build")]


def test_every_python_file_is_in_a_shipped_package() -> None:
    packages = _packages()
    missing = [
        str(f.relative_to(ROOT))
        for f in _checkout_files()
        if f.suffix == ".py" and ".".join(f.parent.relative_to(ROOT).parts) not in packages
    ]
    assert not missing, f"not in any package pyproject.toml finds: {missing}"


def test_every_data_file_is_matched_by_a_package_data_glob() -> None:
    shipped = _package_data(_packages())
    missing = [
        str(f.relative_to(ROOT))
        for f in _checkout_files()
        if f.suffix != ".py" and f.resolve() not in shipped
    ]
    assert not missing, f"no [tool.setuptools.package-data] glob ships: {missing}"


def test_the_built_fmus_are_package_data() -> None:
    """Whatever _build holds (the FMUs the backend built) is shipped, by the plant_fmu key."""
    patterns = SETUPTOOLS["package-data"]["plant_fmu"]
    build_dir = fmu_build.BUILD_DIR.relative_to(ROOT / "plant_fmu")
    for plant in fmu_build.PLANTS:
        name = f"{build_dir.as_posix()}/{plant}.fmu"
        assert any(fnmatch.fnmatchcase(name, p) for p in patterns), name


def test_a_file_in_a_new_subfolder_would_be_caught(tmp_path: Path) -> None:
    """The globs reach any depth: a DBC and a mapping in a new folder two levels down are
    shipped by the top-level package's globs, and a file of a kind no glob names is not
    (which the data test above would report)."""
    new = tmp_path / "can_bridge" / "machines" / "new_plant"
    new.mkdir(parents=True)
    for name in ["new_plant.dbc", "new_plant_secoc.dbc", "mapping.toml", "model.xyz"]:
        (new / name).write_text("")
    shipped = {p.name for p in _package_data({"can_bridge"}, tmp_path)}
    assert shipped == {"new_plant.dbc", "new_plant_secoc.dbc", "mapping.toml"}


@pytest.mark.parametrize(("value", "werror"), [("1", True), ("", False), ("0", False)])
def test_werror_only_when_asked(monkeypatch: pytest.MonkeyPatch, value: str, werror: bool) -> None:
    monkeypatch.setenv(fmu_build.WERROR_ENV, value)
    flags = fmu_build.warning_flags()
    assert "-Wall" in flags
    assert "-Wextra" in flags
    assert ("-Werror" in flags) is werror
