"""Runs the real `evoctl` command, or a script of scripts/, in a subprocess on the CPU (for the CLI tests)."""

import os
import signal
import subprocess
import sys
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


# A suite run in the background (`make test &`, a CI runner's non-interactive shell) starts its processes with
# SIGINT ignored, which evoctl keeps ignored, so the Ctrl-C tests would see their runs go on to the end: there
# each child resets it and execs the interpreter (a `preexec_fn` would fork a multithreaded JAX process)
_DEFAULT_SIGINT = [
    "-c",
    "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
    "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])",
]


def _interruptible() -> list[str]:
    return _DEFAULT_SIGINT if signal.getsignal(signal.SIGINT) is signal.SIG_IGN else []


def run_python(*args, cwd=None, env_extra=None, timeout=600) -> subprocess.CompletedProcess:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", **(env_extra or {})}
    return subprocess.run(
        [sys.executable, *_interruptible(), *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def run_evoctl(*args, cwd=None, env_extra=None, timeout=600) -> subprocess.CompletedProcess:
    return run_python("-m", "evoctl", *args, cwd=cwd, env_extra=env_extra, timeout=timeout)


def run_gpu_script(name: str, tmp_path: Path, timeout: int, **settings: str) -> subprocess.CompletedProcess:
    """A dry run of scripts/<name> on the CPU, as the device call runs it: a bare environment (no inherited
    XLA or JAX settings), this interpreter as PYTHON, OUT=tmp_path/out, WORK, a private compilation cache,
    and the script's own `settings`."""
    env = {
        "PATH": "/usr/bin:/bin",
        "HOME": str(tmp_path),
        "JAX_PLATFORMS": "cpu",
        "PYTHON": sys.executable,
        "OUT": str(tmp_path / "out"),
        "WORK": str(tmp_path / "work"),
        "EVOCTL_COMPILATION_CACHE": str(tmp_path / "xla"),
        **settings,
    }
    return subprocess.run(
        ["bash", str(SCRIPTS / name)],
        cwd=SCRIPTS.parent,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
