"""Strict JSON (RFC 8259) for summaries and reports: no ``NaN`` or ``Infinity`` tokens, which
Python's ``json`` writes by default and strict parsers (``jq``, JavaScript, Go) refuse.

A non-finite float is written as ``null``. Where one can occur the field's documentation says
what ``null`` means there (e.g. the lower bound of a one-sided H2 interval, −∞)."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np


def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float (NumPy's too) replaced by None, NumPy scalars by Python's."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return json_safe(obj.item())
    return obj


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`json_safe` ``(obj)``, refusing anything non-finite left over."""
    return json.dumps(json_safe(obj), allow_nan=False, **kwargs)
