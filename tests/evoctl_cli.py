"""Runs the real `evoctl` command in a subprocess, on the CPU (shared by the CLI tests)."""

import os
import subprocess
import sys


def run_evoctl(*args, cwd=None, env_extra=None, timeout=600) -> subprocess.CompletedProcess:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", **(env_extra or {})}
    return subprocess.run(
        [sys.executable, "-m", "evoctl", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
