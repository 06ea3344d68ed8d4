"""Plant models packaged as FMI 2.0 Co-Simulation FMUs.

``fmu_path(name)`` returns the path of a built FMU; ``python -m plant_fmu``
lists, builds and describes plants. This package imports only the standard
library so that the install's build backend can use it.
"""

from __future__ import annotations

from pathlib import Path

from hilcan.errors import BuildError
from plant_fmu.build import BUILD_DIR, PLANTS, build_fmu, load_plant

__all__ = ["PLANTS", "build_fmu", "fmu_path", "load_plant"]


def fmu_path(name: str, build: bool = False) -> Path:
    """Path of the built FMU of plant ``name``.

    The install builds every FMU; with ``build=True`` a missing FMU is built
    now instead of raising.
    """
    if name not in PLANTS:
        raise BuildError(f"unknown plant {name!r}; known plants: {', '.join(PLANTS)}")
    path = BUILD_DIR / f"{name}.fmu"
    if not path.is_file():
        if not build:
            raise BuildError(
                f"{path} is missing: reinstall hilcan or run "
                f"`python -m plant_fmu build --plant {name}`"
            )
        build_fmu(name)
    return path
