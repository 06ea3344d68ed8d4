"""In-tree PEP 517 build backend: builds every plant FMU into
``plant_fmu/_build/`` and then delegates to setuptools, which packages the
FMUs as package data. Both ``pip install .`` and ``pip install -e .`` go
through here, so an install always carries freshly built FMUs. An FMU already
built from the present sources is kept (``plant_fmu.build.fmu_is_current``).
The compiled codec (``can_bridge/protocol/_ccodec``, generated from every DBC
file, ``plant_fmu.build.build_codec``) is built next, every time.

The wheel holds the FMUs' shared libraries, so it is tagged for the platform
that built it (``py3-none-linux_x86_64``), not ``any``. The sdist holds sources
only (MANIFEST.in prunes ``_build``): a wheel made from it compiles the FMUs.
"""

from __future__ import annotations

import sysconfig
import tomllib
from pathlib import Path

from setuptools import build_meta as _setuptools

from plant_fmu.build import build_all, build_codec

get_requires_for_build_wheel = _setuptools.get_requires_for_build_wheel
get_requires_for_build_sdist = _setuptools.get_requires_for_build_sdist
get_requires_for_build_editable = _setuptools.get_requires_for_build_editable
prepare_metadata_for_build_wheel = _setuptools.prepare_metadata_for_build_wheel
prepare_metadata_for_build_editable = _setuptools.prepare_metadata_for_build_editable
build_sdist = _setuptools.build_sdist


def _version() -> str:
    data = tomllib.loads((Path(__file__).parent.parent / "pyproject.toml").read_text())
    return data["project"]["version"]


def _build_fmus() -> None:
    for path in build_all(version=_version()):
        print(f"hilcan: built {path}", flush=True)


def _build_codec() -> None:
    path = build_codec(say=lambda line: print(f"hilcan: {line}", flush=True))
    print(f"hilcan: built {path}", flush=True)


def _platform_tagged(config_settings: dict | None) -> dict:
    """``config_settings`` with bdist_wheel's ``--plat-name`` set to this platform (the
    FMUs' binaries are this platform's), unless the caller already chose one."""
    settings = dict(config_settings or {})
    options = settings.get("--build-option", [])
    options = options.split() if isinstance(options, str) else list(options)
    if not any(o.startswith("--plat-name") for o in options):
        options += ["--plat-name", sysconfig.get_platform().replace("-", "_").replace(".", "_")]
    settings["--build-option"] = options
    return settings


def build_wheel(wheel_directory, config_settings=None, metadata_directory=None):
    _build_fmus()
    _build_codec()
    return _setuptools.build_wheel(
        wheel_directory, _platform_tagged(config_settings), metadata_directory
    )


def build_editable(wheel_directory, config_settings=None, metadata_directory=None):
    _build_fmus()
    _build_codec()
    return _setuptools.build_editable(wheel_directory, config_settings, metadata_directory)
