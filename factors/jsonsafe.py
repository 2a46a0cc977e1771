"""JSON-safe copies of estimator outputs: numpy arrays to lists, non-finite floats to ``None``.

One implementation for the summaries, checkpoints and benchmark files: ``json.dumps`` would
otherwise write ``NaN``/``Infinity``, which is not JSON.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def jsonable(value: Any) -> Any:
    """A copy of ``value`` that ``json.dumps`` writes as standard JSON: dicts (keys to ``str``),
    lists, tuples and arrays to lists, numpy scalars to Python numbers, NaN and infinities to
    ``None``; other values unchanged."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "biu" or (value.dtype.kind == "f" and np.isfinite(value).all()):
            return value.tolist()
        return jsonable(value.tolist())
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value
