"""hilcan: hardware-in-the-loop co-simulation over CAN.

This package holds the command line and the launcher (the composition root).
Components (plant_fmu, can_bridge, controller) import only the two leaf
modules below it that have no dependencies: this ``__init__`` (the version)
and :mod:`hilcan.errors` (the exception tree).
"""

from importlib import metadata as _metadata

try:
    __version__: str = _metadata.version("hilcan")
except _metadata.PackageNotFoundError:  # running from a source tree without install
    __version__ = "0+unknown"
