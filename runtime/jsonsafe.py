"""JSON-safe values: the one converter of the project's JSON outputs.

:func:`jsonable` turns what the runtime and the test bench put in JSON
(numpy scalars and arrays, tuples, paths, non-finite floats) into plain JSON
values; :func:`write_json` writes a document the way every ``*.json`` output
is written (sorted keys, indent 2, no NaN). numpy and the standard library only.
"""
from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["jsonable", "write_json"]


def jsonable(obj: Any, keep_nan: bool = False) -> Any:
    """``obj`` as plain JSON values; non-finite floats become ``None`` unless ``keep_nan``.

    Mappings get string keys, sequences and arrays become lists, numpy scalars
    Python numbers; anything else (paths, dates) its ``str``.
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if keep_nan or math.isfinite(value) else None
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v, keep_nan) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [jsonable(v, keep_nan) for v in obj]
    return str(obj)


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``jsonable(obj)`` to ``path`` (sorted keys, indent 2, trailing newline; folder created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(jsonable(obj), indent=2, sort_keys=True, allow_nan=False) + "\n")
    return path
