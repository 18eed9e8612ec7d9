"""What every command shares at the bottom of the stack: the user's-mistake error, the
``--json PATH`` writer and the atomic writer of derived files (caches). Nothing here imports
upward (docs/ARCHITECTURE.md, "Layers")."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


class UserError(Exception):
    """A mistake the user can fix (bad path, unknown config, ...): printed as one line."""


def write_json(path: str | Path | None, payload: dict) -> None:
    """Write a subcommand's JSON result (``--json PATH``)."""
    if not path:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2, sort_keys=False) + "\n")


def replace_atomically(path: str | Path, write) -> None:
    """Write ``path`` through ``write(file)`` into a temporary file of this writer's own beside
    it, then replace ``path`` in one rename: an interrupted writer leaves no half file, and two
    processes deriving the same file at once (the recipe's two variants opening one cache)
    each replace it whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
