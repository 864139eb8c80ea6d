"""Timestamps in text files, written so that reading them back gives the same float64 seconds.

Epoch timestamps (TUM 1.3e9 s, EuRoC 1.4e9 s) sit where a float64 resolves only ~2.4e-7 s, so ``1403715274.1``
is stored as 1403715274.0999999046; printed with ``%.9f`` it becomes ``...099999905``. Writing the shortest
decimal that reads back to the same float64 (Python's ``repr``), padded to 9 decimals, prints
``1403715274.100000000`` instead, and reads back bit for bit. EuRoC's integer nanoseconds are converted with a
single rounding for the same reason.
"""

from __future__ import annotations

from decimal import Decimal

import numpy as np

_NS = 10**9


def format_timestamp(t: float) -> str:
    """``t`` seconds with 9 decimals, from the shortest decimal that round-trips (``float(s) == t``)."""
    return f"{Decimal(repr(float(t))):.9f}"


def seconds_to_ns(t: float) -> int:
    """``t`` seconds as integer nanoseconds, from the shortest decimal that round-trips."""
    return int(Decimal(repr(float(t))).scaleb(9).to_integral_value())


def ns_to_seconds(ns) -> np.ndarray:
    """(N,) float64 seconds of integer nanoseconds (int64 or Python ints), each rounded once."""
    ns = np.asarray(ns, dtype=np.int64)
    whole, frac = np.divmod(ns, _NS)
    return whole.astype(np.float64) + frac.astype(np.float64) / 1e9
