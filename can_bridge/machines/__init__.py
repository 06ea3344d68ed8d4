"""The machines the bridge can stand in for: one folder per machine, found by name.

A machine is the CAN side of a plant, as the bus sees it::

    can_bridge/machines/<name>/
        <name>.dbc      the protocol: frame IDs, signals, scaling, ranges, cycle times
        secoc.dbc       optional: the authenticated command layout (SecOC-style overlay)
        mapping.toml    FMU variables <-> DBC signals (see :mod:`can_bridge.mapping`)
        <name>_<variant>.dbc + mapping_<variant>.toml
                        optional: another protocol of the same machine (e.g. ``classic``,
                        a classic CAN fallback of a CAN FD protocol), chosen by a
                        scenario's ``[run] protocol = "<variant>"``

Nothing else lists machines: :func:`machines` is the folders that hold a protocol.

A user's own machine is a folder of the same shape that also holds its FMU (any FMI 2.0
co-simulation FMU, from any tool): ``<name>.dbc`` (or the one DBC there), ``mapping.toml``
and one ``*.fmu``; :func:`load_machine` finds them (``hilcan bridge --machine DIR``,
``[run] machine = "DIR"``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from hilcan.errors import ConfigError

__all__ = [
    "MACHINES_DIR",
    "Machine",
    "load_machine",
    "machine_dir",
    "machines",
    "mapping_file",
    "protocol_file",
    "protocol_variants",
    "secoc_file",
]

#: Folder of the shipped machines, one sub-folder each.
MACHINES_DIR: Path = Path(__file__).parent

#: A machine (plant) name: a Python-identifier-like folder name.
NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def machine_dir(name: str, root: Path | None = None) -> Path:
    """The folder of machine ``name`` (it need not exist)."""
    return (MACHINES_DIR if root is None else root) / name


def protocol_file(name: str, root: Path | None = None, variant: str | None = None) -> Path:
    """The protocol DBC of machine ``name`` (it need not exist): ``<name>.dbc``, or
    ``<name>_<variant>.dbc`` for one of its protocol variants."""
    return machine_dir(name, root) / (f"{name}.dbc" if variant is None else f"{name}_{variant}.dbc")


def secoc_file(name: str, root: Path | None = None) -> Path:
    """The authenticated command layout of machine ``name`` (it need not exist)."""
    return machine_dir(name, root) / "secoc.dbc"


def mapping_file(name: str, root: Path | None = None, variant: str | None = None) -> Path:
    """The FMU <-> DBC mapping of machine ``name`` (it need not exist): ``mapping.toml``, or
    ``mapping_<variant>.toml`` for one of its protocol variants."""
    return machine_dir(name, root) / (
        "mapping.toml" if variant is None else f"mapping_{variant}.toml"
    )


def protocol_variants(name: str, root: Path | None = None) -> list[str]:
    """The protocol variants of machine ``name``: each ``<variant>`` with both
    ``<name>_<variant>.dbc`` and ``mapping_<variant>.toml`` in its folder."""
    folder = machine_dir(name, root)
    if not folder.is_dir():
        return []
    found = (p.stem[len(name) + 1 :] for p in folder.glob(f"{name}_*.dbc"))
    return sorted(v for v in found if NAME_RE.match(v) and mapping_file(name, root, v).is_file())


def machines(root: Path | None = None) -> list[str]:
    """Names of the machines: the folders under ``root`` that hold ``<name>/<name>.dbc``."""
    folder = MACHINES_DIR if root is None else root
    return sorted(
        p.name
        for p in folder.iterdir()
        if p.is_dir() and NAME_RE.match(p.name) and protocol_file(p.name, folder).is_file()
    )


@dataclass(frozen=True)
class Machine:
    """A user's machine folder: its FMU, protocol DBC and mapping.

    Attributes
    ----------
    name : str
        The folder's name.
    folder : Path
        The folder.
    fmu : Path
        Its FMU.
    protocol : Path
        Its protocol DBC.
    mapping : Path
        Its FMU <-> DBC mapping.
    """

    name: str
    folder: Path
    fmu: Path
    protocol: Path
    mapping: Path


def load_machine(folder: str | Path) -> Machine:
    """The machine in ``folder``: one ``*.fmu``, its protocol DBC and ``mapping.toml``.

    The protocol is ``<folder name>.dbc``, or else the one ``*.dbc`` that is not
    ``secoc.dbc``.

    Raises
    ------
    ConfigError
        Every file that is missing or ambiguous, named.
    """
    path = Path(folder).expanduser()
    if not path.is_dir():
        raise ConfigError(f"{path}: no such machine folder")
    problems: list[str] = []
    fmus = sorted(path.glob("*.fmu"))
    if len(fmus) != 1:
        found = ", ".join(p.name for p in fmus) or "none"
        problems.append(f"{path}: needs exactly one *.fmu (found: {found})")
    dbc = path / f"{path.name}.dbc"
    if not dbc.is_file():
        dbcs = [p for p in sorted(path.glob("*.dbc")) if p.name != "secoc.dbc"]
        if len(dbcs) == 1:
            dbc = dbcs[0]
        else:
            found = ", ".join(p.name for p in dbcs) or "none"
            problems.append(f"{path}: needs its protocol {dbc.name} or one *.dbc (found: {found})")
    mapping = path / "mapping.toml"
    if not mapping.is_file():
        problems.append(f"{path}: needs mapping.toml (FMU variables <-> DBC signals)")
    if problems:
        raise ConfigError(f"{path}: not a machine folder", problems)
    return Machine(path.name, path.resolve(), fmus[0].resolve(), dbc.resolve(), mapping.resolve())
