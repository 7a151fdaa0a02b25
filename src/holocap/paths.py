"""Where holocap keeps caches: one root, configurable by environment variable."""

from __future__ import annotations

import os
from pathlib import Path

CACHE_ENV_VAR = "HOLOCAP_CACHE_DIR"


def cache_root() -> Path:
    """The cache root: ``$HOLOCAP_CACHE_DIR`` if set, else ``~/.cache/holocap``."""
    configured = os.environ.get(CACHE_ENV_VAR)
    return Path(configured) if configured else Path.home() / ".cache" / "holocap"


def anny_cache_dir() -> Path:
    """Anny's model-data cache (built on first use, about a minute on 2 cores)."""
    return cache_root() / "anny"
