"""Runs the real `evoctl` command, or a script of scripts/, in a subprocess on the CPU (for the CLI tests)."""

import os
import subprocess
import sys
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def run_python(*args, cwd=None, env_extra=None, timeout=600) -> subprocess.CompletedProcess:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", **(env_extra or {})}
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )


def run_evoctl(*args, cwd=None, env_extra=None, timeout=600) -> subprocess.CompletedProcess:
    return run_python("-m", "evoctl", *args, cwd=cwd, env_extra=env_extra, timeout=timeout)
