"""Plane geometry shared by the data pipeline, the simulator and ingest (no JAX needed to import)."""

from __future__ import annotations

import math


def wrap_angle(a):
    """Angles → [−π, π) as (a + π) mod 2π − π, for floats, numpy arrays and JAX arrays alike."""
    if isinstance(a, (list, tuple)):
        import numpy as np

        a = np.asarray(a)
    return (a + math.pi) % (2 * math.pi) - math.pi
