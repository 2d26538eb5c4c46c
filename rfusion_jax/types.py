"""Pytrees that several modules share: frozen dataclasses registered with JAX."""

from __future__ import annotations

import dataclasses
from typing import TypeVar

import jax

T = TypeVar("T")


def pytree_dataclass(cls: type[T]) -> type[T]:
    """A frozen dataclass whose fields are all pytree leaves, with `.replace(**changes)`."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    cls.replace = dataclasses.replace
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])


@pytree_dataclass
class RangeReading:
    """One round-trip range measurement (§3 Step 1).

    `round_trip` is 0 where invalid; `snr_db` is kept (the rotation rule of §4.3 reads it) and is
    0 only for non-finite input.
    """

    round_trip: jax.Array  # () m: ‖p - tx‖ + ‖p - rx‖ plus noise
    snr_db: jax.Array      # () dB
    valid: jax.Array       # () bool: snr_db >= threshold and finite


@pytree_dataclass
class Estimate:
    """A trilateration result (§4.3)."""

    position: jax.Array   # (3,) m, always finite
    residuals: jax.Array  # (N,) m, signed bistatic residuals; 0 in invalid slots
    inliers: jax.Array    # (N,) bool: valid and not rejected as outliers
    ok: jax.Array         # () bool: enough inliers and a well-conditioned fix
