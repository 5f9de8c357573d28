"""What the tuner's commands write as they go: progress bars and JSON files."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def progress_bar(enabled, **kw):
    """A tqdm bar on stderr (``enabled`` False: a silent one)."""
    from tqdm import tqdm

    return tqdm(disable=not enabled, file=sys.stderr, dynamic_ncols=True, **kw)


def write_json(path, obj) -> None:
    """Write ``obj`` to ``path`` as indented JSON (NumPy scalars as floats)."""
    Path(path).write_text(json.dumps(obj, indent=2, default=float) + "\n")
