"""Values that strict JSON can hold: NaN and ±inf become None (JSON has no NaN).

One conversion for every writer of lsctl's JSON (the wire's slow path, run-file
events, reports, move metrics, the CLI's ``--json``): mappings get string keys,
tuples and arrays become lists, numpy scalars Python numbers, and any other object
its ``str``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["strict_json"]


def strict_json(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by None, recursively.

    Parameters
    ----------
    obj : any
        Nested dicts, lists, tuples, numpy arrays and scalars, numbers, strings.

    Returns
    -------
    any
        Built of dict (str keys), list, str, int, float (finite), bool and None only.
    """
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): strict_json(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [strict_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return strict_json(obj.tolist())
    if isinstance(obj, np.generic):
        return strict_json(obj.item())
    return str(obj)
