"""The machines the bridge can stand in for: one folder per machine, found by name.

A machine is the CAN side of a plant, as the bus sees it::

    can_bridge/machines/<name>/
        <name>.dbc      the protocol: frame IDs, signals, scaling, ranges, cycle times
        secoc.dbc       optional: the authenticated command layout (SecOC-style overlay)
        mapping.toml    FMU variables <-> DBC signals (see :mod:`can_bridge.mapping`)

Nothing else lists machines: :func:`machines` is the folders that hold a protocol.
"""

from __future__ import annotations

import re
from pathlib import Path

__all__ = [
    "MACHINES_DIR",
    "machine_dir",
    "machines",
    "mapping_file",
    "protocol_file",
    "secoc_file",
]

#: Folder of the shipped machines, one sub-folder each.
MACHINES_DIR: Path = Path(__file__).parent

#: A machine (plant) name: a Python-identifier-like folder name.
NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def machine_dir(name: str, root: Path | None = None) -> Path:
    """The folder of machine ``name`` (it need not exist)."""
    return (MACHINES_DIR if root is None else root) / name


def protocol_file(name: str, root: Path | None = None) -> Path:
    """The protocol DBC of machine ``name`` (it need not exist)."""
    return machine_dir(name, root) / f"{name}.dbc"


def secoc_file(name: str, root: Path | None = None) -> Path:
    """The authenticated command layout of machine ``name`` (it need not exist)."""
    return machine_dir(name, root) / "secoc.dbc"


def mapping_file(name: str, root: Path | None = None) -> Path:
    """The FMU <-> DBC mapping of machine ``name`` (it need not exist)."""
    return machine_dir(name, root) / "mapping.toml"


def machines(root: Path | None = None) -> list[str]:
    """Names of the machines: the folders under ``root`` that hold ``<name>/<name>.dbc``."""
    folder = MACHINES_DIR if root is None else root
    return sorted(
        p.name
        for p in folder.iterdir()
        if p.is_dir() and NAME_RE.match(p.name) and protocol_file(p.name, folder).is_file()
    )
