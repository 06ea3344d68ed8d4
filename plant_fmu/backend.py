"""In-tree PEP 517 build backend: builds every plant FMU into
``plant_fmu/_build/`` and the compiled codec into ``can_bridge/protocol/``
(generated from every DBC file), then delegates to setuptools, which packages
them as package data. Both ``pip install .`` and ``pip install -e .`` go
through here, so an install always carries freshly built FMUs and codec.
"""

from __future__ import annotations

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


def build_wheel(wheel_directory, config_settings=None, metadata_directory=None):
    _build_fmus()
    _build_codec()
    return _setuptools.build_wheel(wheel_directory, config_settings, metadata_directory)


def build_editable(wheel_directory, config_settings=None, metadata_directory=None):
    _build_fmus()
    _build_codec()
    return _setuptools.build_editable(wheel_directory, config_settings, metadata_directory)
