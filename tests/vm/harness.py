"""Run a shell command as root inside a small VM that has real SocketCAN, and get back its
exit status and output.

The VM is virtme-ng (``vng``) booting Debian's kernel (``linux-image-amd64``, which has CAN,
CAN_RAW and CAN_VCAN as modules) under qemu's software emulation (``--disable-kvm``: these
machines have no hardware virtualisation), with no network device. The guest sees the host's
``/`` read-only over 9p, with writable overlays on /tmp, /etc, /var and the like, so the
repository and the project's venv work inside unchanged. ``.ci/vm_deps.sh`` installs it all.

The command runs from a wrapper script that prints a start sentinel, the command's output
(stdout and stderr), and an end sentinel carrying its exit status; each sentinel holds a fresh
random token, so nothing the command prints can be taken for one. Kernel and virtme-ng noise
outside the sentinels is kept apart (``VmResult.console``).
"""

from __future__ import annotations

import os
import re
import secrets
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
#: Where .ci/vm_deps.sh puts virtme-ng (a venv of its own, apart from the project's).
VNG_VENV_BIN = REPO / ".ci" / ".vng-venv" / "bin"
VM_DEPS = ".ci/vm_deps.sh"
#: Guest PATH after the project's venv bin: the system's, sbin included (ip, modprobe).
SYSTEM_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"


class VmError(RuntimeError):
    """The VM did not boot, or the command's output never came back; carries the console."""

    def __init__(self, message: str, console: str = "") -> None:
        self.console = console
        super().__init__(f"{message}\n--- vng console ---\n{console}" if console else message)


@dataclass(frozen=True)
class VmHost:
    """What this host runs the VM with."""

    vng: Path
    kernel: Path
    qemu: Path


@dataclass
class VmResult:
    """One command's run in the VM."""

    exit_code: int
    output: str  # what the command printed (stdout and stderr, in order)
    console: str  # everything vng printed, sentinels and kernel messages included
    boot_s: float  # from starting vng to the command starting inside the guest
    run_s: float  # the command's own run time
    total_s: float  # from starting vng to vng exiting
    kernel: Path = field(default_factory=Path)


def _kernel_with_vcan() -> Path | None:
    """The newest /boot/vmlinuz-* whose modules include vcan."""
    candidates = []
    for image in Path("/boot").glob("vmlinuz-*"):
        release = image.name.removeprefix("vmlinuz-")
        modules = Path("/lib/modules", release, "kernel/drivers/net/can")
        if any(modules.glob("vcan.ko*")):
            candidates.append(image)
    if not candidates:
        return None

    def version_key(path: Path) -> list[int]:
        return [int(n) for n in re.findall(r"\d+", path.name)]

    return max(candidates, key=version_key)


def find_vm_host() -> VmHost | str:
    """The tools to boot the VM, or the reason this host cannot (a test's skip reason)."""
    install = f"run {VM_DEPS} as root to install it"
    vng = shutil.which("vng") or shutil.which("vng", path=str(VNG_VENV_BIN))
    if vng is None:
        return f"no vng (virtme-ng) on PATH or in {VNG_VENV_BIN}: {install}"
    qemu = shutil.which("qemu-system-x86_64")
    if qemu is None:
        return f"no qemu-system-x86_64 (Debian qemu-system-x86): {install}"
    if shutil.which("busybox") is None:
        return (
            f"no busybox (Debian busybox-static; virtme-ng builds its initramfs with it): {install}"
        )
    kernel = _kernel_with_vcan()
    if kernel is None:
        return (
            "no kernel image /boot/vmlinuz-* with the vcan module in /lib/modules "
            f"(Debian linux-image-amd64): {install}"
        )
    if not os.access(kernel, os.R_OK):
        return f"kernel image {kernel} is not readable by this user (Debian installs it 0600)"
    return VmHost(vng=Path(vng), kernel=kernel, qemu=Path(qemu))


#: The 9p tag of a second, cached view of the host's / (see ``_wrapper``).
CACHED_TAG = "hilcan-cached-root"
CACHED_SHARE = (
    f"-fsdev local,id=hilcanroot,path=/,security_model=none,readonly=on,multidevs=remap "
    f"-device virtio-9p-pci,fsdev=hilcanroot,mount_tag={CACHED_TAG}"
)


def cached_paths(cwd: Path) -> list[Path]:
    """The host trees the guest reads most: the repository, this venv, its base Python."""
    paths = {cwd.resolve(), Path(sys.prefix).resolve(), Path(sys.base_prefix).resolve()}
    # Drop paths inside others (a .venv inside the repository is covered by the repository).
    return sorted(p for p in paths if not any(o != p and o in p.parents for o in paths))


def _wrapper(command: str, token: str, cwd: Path, env: Mapping[str, str]) -> str:
    exports = "".join(f"export {k}={shlex.quote(v)}\n" for k, v in env.items())
    # vng mounts the root with 9p's default cache=none: every stat and read is a round trip to
    # qemu, which makes a Python start take seconds under emulation. A second share of / mounted
    # cache=loose (safe: read-only, and nothing on the host changes during a test), bind-mounted
    # over the trees Python reads, makes imports about three times faster.
    cached = "/run/hilcan-cached-root"
    binds = "".join(
        f"mount --bind {cached}{shlex.quote(str(p))} {shlex.quote(str(p))}\n"
        for p in cached_paths(cwd)
    )
    return (
        "#!/bin/bash\n"
        f"mkdir -p {cached} && mount -t 9p -o ro,trans=virtio,version=9p2000.L,cache=loose,"
        f"access=any,msize=524288 {CACHED_TAG} {cached} && {{\n{binds}}}\n"
        f"cd {shlex.quote(str(cwd))} || exit 1\n"
        f"{exports}"
        f"echo 'HILCAN-VM-BEGIN {token}'\n"
        f"bash -c {shlex.quote(command)} </dev/null 2>&1\n"
        "status=$?\n"
        f'echo "HILCAN-VM-END {token} status=$status"\n'
    )


def guest_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """The guest's environment: this Python's venv first on PATH, the host's PYTHONPATH,
    unbuffered Python output."""
    env = {
        "PATH": f"{Path(sys.executable).parent}:{SYSTEM_PATH}",
        "HOME": "/tmp",
        "LANG": "C.UTF-8",
        "PYTHONUNBUFFERED": "1",
        "PYTHONDONTWRITEBYTECODE": "1",  # the guest's / is read-only
    }
    if os.environ.get("PYTHONPATH"):  # a checkout run through PYTHONPATH is the one the guest runs
        env["PYTHONPATH"] = os.environ["PYTHONPATH"]
    env.update(extra or {})
    return env


def run_in_vm(
    command: str,
    *,
    host: VmHost | None = None,
    cwd: Path = REPO,
    env: Mapping[str, str] | None = None,
    timeout_s: float = 900.0,
    memory: str = "1G",
    cpus: int = 2,
    echo: bool = False,
) -> VmResult:
    """Boot the VM, run ``command`` with ``bash -c`` as root in ``cwd``, and return its exit
    status and output. ``env`` adds to ``guest_env()``. ``echo`` copies the console to this
    process's stderr as it comes. Raises ``VmError`` when the VM cannot deliver a result."""
    found = host if host is not None else find_vm_host()
    if isinstance(found, str):
        raise VmError(found)
    token = secrets.token_hex(8)
    begin, end = f"HILCAN-VM-BEGIN {token}", re.compile(rf"HILCAN-VM-END {token} status=(\d+)")
    with tempfile.TemporaryDirectory(prefix="hilcan-vm-") as tmp:
        # A host path the guest sees through its read-only 9p root.
        script = Path(tmp, "guest.sh")
        script.write_text(_wrapper(command, token, cwd, guest_env(env)))
        script.chmod(0o755)
        argv = [
            str(found.vng),
            "--run", str(found.kernel),
            "--disable-kvm",  # software emulation: no vmx/svm here
            "--force-9p",
            "--user", "root",
            "--memory", memory,
            "--cpus", str(cpus),
            "--cwd", str(cwd),
            f"--qemu-opts={CACHED_SHARE}",
            "--exec", f"bash {shlex.quote(str(script))}",
        ]  # fmt: skip
        # No --network: the guest has loopback only. vng's own helpers come from its venv.
        vng_env = dict(os.environ)
        vng_env["PATH"] = f"{found.vng.parent}:{vng_env.get('PATH', SYSTEM_PATH)}"
        return _run_vng(argv, vng_env, begin, end, timeout_s, echo, found.kernel)


def _run_vng(
    argv: list[str],
    env: dict[str, str],
    begin: str,
    end: re.Pattern[str],
    timeout_s: float,
    echo: bool,
    kernel: Path,
) -> VmResult:
    # vng's output goes to a pipe that this process reads (qemu reopens a stdout that is a
    # file and truncates it, so never redirect it to one).
    start = time.monotonic()
    proc = subprocess.Popen(
        argv,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env=env,
        start_new_session=True,  # so a timeout can end qemu with vng
    )
    lines: list[tuple[float, str]] = []

    def read() -> None:
        assert proc.stdout is not None
        for raw in proc.stdout:
            line = raw.decode(errors="replace").rstrip("\r\n").replace("\r", "")
            lines.append((time.monotonic(), line))
            if echo:
                print(line, file=sys.stderr, flush=True)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        reader.join(timeout=5)
        raise VmError(f"the VM did not finish in {timeout_s:.0f} s", _text(lines)) from None
    reader.join(timeout=5)
    total = time.monotonic() - start

    begin_at = next((i for i, (_, line) in enumerate(lines) if line.endswith(begin)), None)
    if begin_at is None:
        raise VmError(
            f"the VM did not start the command (vng exit {proc.returncode})", _text(lines)
        )
    for j in range(begin_at + 1, len(lines)):
        match = end.search(lines[j][1])
        if match:
            # The command's last line may lack a newline and share the sentinel's line.
            tail = lines[j][1][: match.start()]
            body = [line for _, line in lines[begin_at + 1 : j]] + ([tail] if tail else [])
            return VmResult(
                exit_code=int(match.group(1)),
                output="\n".join(body),
                console=_text(lines),
                boot_s=lines[begin_at][0] - start,
                run_s=lines[j][0] - lines[begin_at][0],
                total_s=total,
                kernel=kernel,
            )
    raise VmError(
        f"the command's end never came back from the VM (vng exit {proc.returncode}; "
        "did the guest crash or run out of memory?)",
        _text(lines),
    )


def _text(lines: list[tuple[float, str]]) -> str:
    return "\n".join(line for _, line in lines)


STEP_RESULT = re.compile(r"^=== (ok|FAIL) (\S+)")
METRIC = re.compile(r"^metric (\w+)=(\S+)$")


def step_results(output: str) -> dict[str, bool]:
    """``{step name: passed}`` from a guest script's ``=== ok NAME`` / ``=== FAIL NAME`` lines."""
    results: dict[str, bool] = {}
    for line in output.splitlines():
        match = STEP_RESULT.match(line)
        if match:
            results[match.group(2)] = match.group(1) == "ok"
    return results


def step_output(output: str, name: str) -> str:
    """What step ``name`` printed, between its ``=== step`` line and its result line."""
    lines = output.splitlines()
    try:
        first = lines.index(f"=== step {name}")
    except ValueError:
        return ""
    body = []
    for line in lines[first + 1 :]:
        match = STEP_RESULT.match(line)
        if match and match.group(2) == name:
            break
        body.append(line)
    return "\n".join(body)


def metrics(text: str) -> dict[str, float]:
    """``{name: value}`` from ``metric NAME=VALUE`` lines (a later line wins)."""
    found: dict[str, float] = {}
    for line in text.splitlines():
        match = METRIC.match(line.strip())
        if match:
            found[match.group(1)] = float(match.group(2))
    return found
