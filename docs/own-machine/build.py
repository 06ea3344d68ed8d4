"""Build dc_motor.fmu (FMI 2.0 Co-Simulation) from dc_motor.c and modelDescription.xml.

Usage::

    python docs/own-machine/build.py            # writes docs/own-machine/dc_motor.fmu
    python docs/own-machine/build.py --out DIR  # writes DIR/dc_motor.fmu

It compiles ``dc_motor.c`` with the C compiler (``$CC``, else ``cc`` or ``gcc``) into
``binaries/linux64/dc_motor.so`` and zips it with ``modelDescription.xml`` and the
sources (so ``fmpy compile`` rebuilds the FMU elsewhere). The FMI 2.0 headers are the
Modelica Association's (2-clause BSD), taken from hilcan's ``plant_fmu/fmi/include``.
Any tool that exports an FMI 2.0 Co-Simulation FMU would do the same job.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
MODEL = "dc_motor"
HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
CFLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-Wall", "-Wextra", "-Werror")


def fmi_include() -> Path:
    """The folder with the FMI 2.0 headers (hilcan's copy)."""
    import plant_fmu

    return Path(plant_fmu.__file__).parent / "fmi" / "include"


def compiler() -> str:
    """The C compiler: ``$CC``, else ``cc`` or ``gcc`` on PATH."""
    found = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not found:
        raise SystemExit("build.py: no C compiler (set CC, or install gcc)")
    return found


def check_guid(source: Path, description: Path) -> str:
    """The GUID, which the C file and the model description must both carry."""
    in_c = re.search(r'#define DC_MOTOR_GUID "([^"]+)"', source.read_text(encoding="utf-8"))
    in_xml = re.search(r'\bguid="([^"]+)"', description.read_text(encoding="utf-8"))
    if not in_c or not in_xml or in_c.group(1) != in_xml.group(1):
        raise SystemExit(f"build.py: the GUID of {source.name} and {description.name} differ")
    return in_c.group(1)


def build(out_dir: Path, source_dir: Path = HERE) -> Path:
    """Compile and package; returns the path of the ``.fmu``.

    Parameters
    ----------
    out_dir : Path
        Where ``dc_motor.fmu`` is written.
    source_dir : Path
        The folder with ``dc_motor.c`` and ``modelDescription.xml``.
    """
    source = source_dir / f"{MODEL}.c"
    description = source_dir / "modelDescription.xml"
    check_guid(source, description)
    include = fmi_include()
    with tempfile.TemporaryDirectory(prefix=f"{MODEL}-") as tmp:
        binary = Path(tmp) / f"{MODEL}.so"
        cmd = [compiler(), *CFLAGS, f"-I{include}", str(source), "-o", str(binary), "-lm"]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"build.py: {' '.join(cmd)} failed:\n{done.stderr}")
        out_dir.mkdir(parents=True, exist_ok=True)
        fmu = out_dir / f"{MODEL}.fmu"
        with zipfile.ZipFile(fmu, "w", zipfile.ZIP_DEFLATED) as z:
            z.write(description, "modelDescription.xml")
            z.write(binary, f"binaries/linux64/{MODEL}.so")
            z.write(source, f"sources/{MODEL}.c")
            for header in HEADERS:
                z.write(include / header, f"sources/{header}")
    return fmu


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE, help="output folder (default: here)")
    args = parser.parse_args(argv)
    sys.stdout.write(f"{build(args.out)}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
