"""Generator provenance written beside every output: package versions and git sha."""

from __future__ import annotations

import functools
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

PACKAGE_NAME = "vlmplanner-toolkit"


@functools.lru_cache(maxsize=1)
def package_version() -> str:
    try:
        return metadata.version(PACKAGE_NAME)
    except metadata.PackageNotFoundError:
        return "0.0.0+unknown"


@functools.lru_cache(maxsize=1)
def git_sha() -> str:
    """The repository's HEAD sha, or "unknown" outside a git checkout."""
    root = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def generator_info(component: str) -> dict[str, Any]:
    return {
        "package": PACKAGE_NAME,
        "component": component,
        "version": package_version(),
        "git_sha": git_sha(),
    }


def library_versions(
    names: tuple[str, ...] = ("numpy", "pyarrow", "opencv-python-headless"),
) -> dict[str, str]:
    """Installed versions of ``names`` ("absent" when not installed), looked up once per process
    (each lookup scans the installed distributions: milliseconds, on every dataset written)."""
    return dict(_versions(tuple(names)))


@functools.lru_cache(maxsize=16)
def _versions(names: tuple[str, ...]) -> tuple[tuple[str, str], ...]:
    out = []
    for n in names:
        try:
            out.append((n, metadata.version(n)))
        except metadata.PackageNotFoundError:
            out.append((n, "absent"))
    return tuple(out)
