"""What every command shares at the bottom of the stack: the user's-mistake error and the
``--json PATH`` writer. Nothing here imports upward (docs/ARCHITECTURE.md, "Layers")."""

from __future__ import annotations

import json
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
