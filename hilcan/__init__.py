"""hilcan: hardware-in-the-loop co-simulation over CAN.

This package holds the command line and the launcher (the composition root).
Components (plant_fmu, can_bridge, controller) import only the two leaf
modules below it that have no dependencies: this ``__init__`` (the version)
and :mod:`hilcan.errors` (the exception tree).

``__version__`` is looked up in the installed distribution's metadata on first use (a scan
of ``sys.path`` that takes tens of milliseconds), so importing :mod:`hilcan.errors` alone,
as the trace's writer process does, costs nothing more.
"""


def __getattr__(name: str) -> str:
    if name != "__version__":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from importlib import metadata

    try:
        version = metadata.version("hilcan")
    except metadata.PackageNotFoundError:  # running from a source tree without install
        version = "0+unknown"
    globals()["__version__"] = version
    return version
