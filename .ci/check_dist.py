"""Check the built sdist and wheel against the checkout (run by .ci/run after building).

Usage: ``python .ci/check_dist.py DIST_DIR``. DIST_DIR holds one ``hilcan-*.tar.gz`` and one
``hilcan-*.whl``. Every file git tracks under the packages must be in both; the wheel also
holds the FMUs the build made (``plant_fmu/_build/*.fmu``) and the compiled codec
(``can_bridge/protocol/_ccodec*.so``), nothing else besides its metadata, and is tagged for
its platform; the sdist also holds the project files, the tests and the docs, and no built
FMU or codec. Exit 1 with every problem listed.
"""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import tarfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).parent.parent


def _tracked(*paths: str) -> set[str]:
    out = subprocess.run(
        ["git", "ls-files", "-z", "--", *paths], cwd=ROOT, capture_output=True, check=True
    ).stdout.decode()
    return {n for n in out.split("\0") if n}


def _tracked_package_files() -> set[str]:
    """Every tracked file of the top-level packages (the folders with an ``__init__.py``)."""
    top_level = sorted(p.parent.name for p in ROOT.glob("*/__init__.py"))
    return _tracked(*[t for t in top_level if t != "tests"])


def _one(dist: Path, pattern: str) -> Path:
    found = sorted(dist.glob(pattern))
    if len(found) != 1:
        raise SystemExit(f"{dist}: expected one {pattern}, found {[p.name for p in found]}")
    return found[0]


def check(dist: Path) -> list[str]:
    """Every problem of the sdist and the wheel in ``dist``; empty if both are complete."""
    problems: list[str] = []
    files = _tracked_package_files()
    fmus = {f"plant_fmu/_build/{p.name}" for p in (ROOT / "plant_fmu" / "_build").glob("*.fmu")}
    if not fmus:
        problems.append("plant_fmu/_build holds no FMU: build before checking")
    # the compiled codec the backend builds (plant_fmu.build.build_codec), for this Python
    fmus.add(f"can_bridge/protocol/_ccodec{sysconfig.get_config_var('EXT_SUFFIX')}")

    wheel = _one(dist, "hilcan-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        meta = {n for n in names if n.split("/")[0].endswith(".dist-info")}
        entry_points = next(
            (z.read(n).decode() for n in meta if n.endswith("entry_points.txt")), ""
        )
        wheel_meta = next((z.read(n).decode() for n in meta if n.endswith("/WHEEL")), "")
    if "Tag: py3-none-any" in wheel_meta or "Tag: py3-none-" not in wheel_meta:
        problems.append(f"{wheel.name}: carries binaries (the FMUs), so needs a platform tag")
    problems += [f"{wheel.name} lacks {n}" for n in sorted((files | fmus) - names)]
    problems += [
        f"{wheel.name} has {n}, not in the checkout" for n in sorted(names - files - fmus - meta)
    ]
    for script in ("hilcan = hilcan.cli:main", "hilcan-controller = controller.__main__:main"):
        if script not in entry_points:
            problems.append(f"{wheel.name}: no console script {script!r}")

    sdist = _one(dist, "hilcan-*.tar.gz")
    prefix = sdist.name.removesuffix(".tar.gz") + "/"
    with tarfile.open(sdist) as t:
        members = {m.name.removeprefix(prefix) for m in t.getmembers() if m.isfile()}
    project = {"pyproject.toml", "README.md", "LICENSE", "MANIFEST.in"} | _tracked("tests", "docs")
    problems += [f"{sdist.name} lacks {n}" for n in sorted((files | project) - members)]
    problems += [f"{sdist.name} has a built FMU {n}" for n in sorted(members) if n.endswith(".fmu")]
    built_codec = [n for n in sorted(members) if n.startswith("can_bridge/protocol/_ccodec")]
    problems += [f"{sdist.name} has the built codec {n}" for n in built_codec]
    return problems


def main() -> int:
    if len(sys.argv) != 2:
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    problems = check(Path(sys.argv[1]))
    for p in problems:
        print(f"check_dist: {p}", file=sys.stderr)
    if not problems:
        print(f"check_dist: the sdist and the wheel in {sys.argv[1]} ship every package file")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
