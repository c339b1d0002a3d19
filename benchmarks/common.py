"""What the benchmark scripts share: the folder of the real scans beside the checkout, and the key that names a
cached result after everything it depends on, so that a rerun after a change recomputes instead of reprinting."""

from __future__ import annotations

import hashlib
import json
import os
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
    """dpcr_ros's version and a digest of the code a result depends on: the package's Python sources and the
    benchmark scripts beside this file. A commit that touches only docs, tests or other files keeps cached results;
    a change to that code (committed or not) recomputes them."""
    digest = hashlib.sha1()
    package = Path(dpcr_ros.__file__).resolve().parent
    benchmarks = Path(__file__).resolve().parent
    for root in (package, benchmarks):
        for path in sorted(root.rglob("*.py")):
            digest.update(f"{root.name}/{path.relative_to(root).as_posix()}\n".encode())
            digest.update(path.read_bytes())
    return f"{dpcr_ros.__version__}-{digest.hexdigest()[:12]}"


def cache_key(configuration, model_path: str | os.PathLike | None = None) -> str:
    """A short key of a result's configuration (anything JSON can write), the model checkpoint's bytes and the code
    version (code_version): cached results are stored under it."""
    parts = {"configuration": configuration, "code": code_version(),
             "model": file_digest(model_path) if model_path else None}
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:10]
