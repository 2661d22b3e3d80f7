"""Provenance stamped into every results file: git commit, command line, version, machine."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

from guardrl._version import __version__
from guardrl.evaluation.rollout import machine_info

CODE_PATHS = ("src", "benchmarks", "pyproject.toml", "constraints.txt", "Makefile")
"""What a result depends on: a change elsewhere (README, results) does not make it dirty."""



_COMMIT_AT_START: str | None = None



def git_commit() -> str:
    """The git commit the running code came from, read once when the process first asks
    (a stage asks as it starts), with ``+dirty`` if code files differed from it then."""
    global _COMMIT_AT_START
    if _COMMIT_AT_START is None:
        try:
            head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                  check=True, timeout=5).stdout.strip()
            dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no",
                                    "--", *CODE_PATHS], capture_output=True, text=True,
                                   check=True, timeout=5).stdout
            _COMMIT_AT_START = head + ("+dirty" if dirty.strip() else "")
        except (OSError, subprocess.SubprocessError):
            _COMMIT_AT_START = "unknown"
    return _COMMIT_AT_START



def result_header(seconds: float, **extra: Any) -> dict[str, Any]:
    return {
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "git_commit": git_commit(),
        "guardrl_version": __version__,
        "wall_clock_seconds": round(seconds, 2),
        "machine": machine_info(),
        **extra,
    }
