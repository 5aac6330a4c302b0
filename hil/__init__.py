"""qhil's navigation core.

Importing the package points numba's on-disk cache at a directory named by a digest of the
package's sources (unless ``NUMBA_CACHE_DIR`` is set already, which is then left as it is).
numba keys a cached function on its own file alone, while :func:`hil.kernel.run_block` inlines
the strapdown step, the estimator and the rotations from other files: without the digest, an
edit of :mod:`hil.strapdown` alone would leave the old kernel running from the cache.
"""
from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path


def _sources_digest(package: Path) -> str:
    """First 16 hex digits of the SHA-256 of the package's ``*.py`` files (names and contents)."""
    h = hashlib.sha256()
    for p in sorted(package.glob("*.py")):
        h.update(p.name.encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _point_numba_cache() -> None:
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    here = Path(__file__).resolve().parent
    root = here / "__pycache__"
    if not os.access(root if root.is_dir() else here, os.W_OK):
        root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "qhil"
    path = str(root / f"numba-{_sources_digest(here)}")
    os.environ["NUMBA_CACHE_DIR"] = path  # the services' child processes: the same directory
    config = sys.modules.get("numba.core.config")
    if config is not None:  # numba was imported first: it read its configuration already
        config.CACHE_DIR = path


_point_numba_cache()
