"""Content keys and the cache folder.

A content key is the leading hex digits of the SHA-256 of a document: a string as it is, or
a JSON-able dict dumped with sorted keys.  It names cached calibrations (16 digits) and
phase screens (20), turbulence groups (16) and sweep jobs (20); a key changes only when its
document does, so a resumed sweep and a warm cache find their files again.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path


def content_key(doc: str | dict, length: int) -> str:
    """First ``length`` hex digits of the SHA-256 of ``doc`` (a str, or a dict as
    ``json.dumps(doc, sort_keys=True)``)."""
    text = doc if isinstance(doc, str) else json.dumps(doc, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def cache_root(cache_dir: str | Path | None = None) -> Path:
    """The cache folder: ``cache_dir`` if given, else ``$CAOSWEEP_CACHE``, else
    ``~/.cache/caosweep``."""
    if cache_dir is not None:
        return Path(cache_dir)
    env = os.environ.get("CAOSWEEP_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "caosweep"
