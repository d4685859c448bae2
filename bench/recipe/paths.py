"""Where derived files live: synthetic datasets, frame caches, split manifests.

`VISFORCE_CACHE` overrides the default `~/.cache/visforce-bench`. Nothing here is ever
committed; deleting the folder only costs regeneration time.
"""

from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    root = os.environ.get("VISFORCE_CACHE")
    path = Path(root) if root else Path.home() / ".cache" / "visforce-bench"
    path.mkdir(parents=True, exist_ok=True)
    return path
