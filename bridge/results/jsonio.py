"""The run folder's JSON files: strict JSON (no NaN), written atomically, one writer for all of them."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np


def finite_or_null(value: Any) -> Any:
    """JSON-safe copy: NaN/inf (e.g. a 5 s–end figure of a 3 s run) become None, numpy scalars Python."""
    if isinstance(value, dict):
        return {str(k): finite_or_null(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite_or_null(v) for v in value]
    if isinstance(value, np.ndarray):
        return finite_or_null(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: Path, data: dict[str, Any]) -> Path:
    """Write ``data`` as strict, indented JSON; readers never see a half-written file."""
    text = json.dumps(finite_or_null(data), indent=2, default=str, allow_nan=False) + "\n"
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path


def read_json(path: Path) -> dict[str, Any]:
    """A JSON report, or {} when it is missing or unreadable (a host that died before writing it)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}
    return data if isinstance(data, dict) else {}
