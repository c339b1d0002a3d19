"""What the benchmark scripts share: the folder of the real scans beside the checkout, and the key that names a
cached result after everything it depends on, so that a rerun after a change recomputes instead of reprinting."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
from pathlib import Path

import dpcr_ros

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DPCR_SHARED_DATA", ROOT.parent / "shared" / "data"))


def file_digest(path: str | os.PathLike) -> str:
    """SHA-1 of a file's bytes (a model checkpoint)."""
    digest = hashlib.sha1()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def code_version() -> str:
    """dpcr_ros's version and, in a git checkout, the commit of the package (with "+" when it has edits)."""
    package = Path(dpcr_ros.__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(package), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(package), "status", "--porcelain", "--", str(package)],
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit, dirty = "", ""
    return f"{dpcr_ros.__version__}" + (f"-{commit}{'+' if dirty else ''}" if commit else "")


def cache_key(configuration, model_path: str | os.PathLike | None = None) -> str:
    """A short key of a result's configuration (anything JSON can write), the model checkpoint's bytes and the code
    version: cached results are stored under it."""
    parts = {"configuration": configuration, "code": code_version(),
             "model": file_digest(model_path) if model_path else None}
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:10]
