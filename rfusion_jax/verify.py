"""Range-based checks of the retrieval loop (§5): what the simulated loop and the robot share.

Grasping Verification: an item held in the gripper sits at the fingertips, close to the wrist
antennas, so a held target reads a round trip close to the antenna-to-fingertip round trip.
Recovering from Errors: before a retry the robot ranges again from above the estimate; a round
trip far from the one the estimate predicts means the target has moved and calls for another
localization round. When the held item's own tag cannot be read (its dipole fixed across the
antennas' polarization: rotating the gripper turns the item with it, so §4.3's rotation cannot
help), the robot ranges again from beside the pile, still holding it (`hold_decided`): a tag
that answers from the fingertips is held, one that answers from anywhere else is not.

All take arrays (jittable, vmappable, numpy-friendly): one reading, or the readings of a few
poses along a leading axis.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rfusion_jax.rf import round_trip_distance
from rfusion_jax.types import RangeReading


def hold_verified(reading: RangeReading, fingertip: jax.Array, tx: jax.Array, rx: jax.Array,
                  tolerance: float) -> jax.Array:
    """() bool: the target is in the gripper (§5 Grasping Verification).

    True when the reading is valid and its round trip lies within `tolerance` of
    ‖fingertip − tx‖ + ‖fingertip − rx‖, the round trip of a tag held at the fingertip centre.
    An invalid reading verifies nothing.
    """
    expected = round_trip_distance(jnp.asarray(fingertip), jnp.asarray(tx), jnp.asarray(rx))
    return reading.valid & (jnp.abs(reading.round_trip - expected) <= tolerance)


def target_moved(reading: RangeReading, estimate: jax.Array, tx: jax.Array, rx: jax.Array,
                 tolerance: float) -> jax.Array:
    """() bool: the target is no longer where it was localized (§5 Recovering from Errors).

    True when the reading is valid and its round trip differs from the estimate's,
    ‖estimate − tx‖ + ‖estimate − rx‖, by more than `tolerance`. An invalid reading gives no
    evidence of a move.
    """
    predicted = round_trip_distance(jnp.asarray(estimate), jnp.asarray(tx), jnp.asarray(rx))
    return reading.valid & (jnp.abs(reading.round_trip - predicted) > tolerance)


def any_hold_verified(readings: RangeReading, fingertip: jax.Array, tx: jax.Array,
                      rx: jax.Array, tolerance: float) -> tuple[jax.Array, jax.Array]:
    """Several readings (leading axis) from one pose: (index, verified). Multipath only
    lengthens a path, so the hold is verified when any valid reading matches the fingertip
    round trip (`hold_verified`); index is the first that does, else the first valid one, else
    0 (the reading to report)."""
    ok = jax.vmap(lambda r: hold_verified(r, fingertip, tx, rx, tolerance))(readings)
    index = jnp.where(jnp.any(ok), jnp.argmax(ok), jnp.argmax(readings.valid))
    return index, jnp.any(ok)


def hold_decided(readings: RangeReading, fingertips: jax.Array, tx: jax.Array, rx: jax.Array,
                 tolerance: float) -> tuple[jax.Array, jax.Array]:
    """The hold check from several poses (leading axis: readings, fingertips (P, 3), tx, rx)
    when the lifted reading was invalid: (index, held). The first valid reading decides: held
    when it matches its pose's fingertip round trip (`hold_verified`), not held when the tag
    answers from elsewhere (the pile). With no valid reading the target answers nowhere: held,
    by elimination (its dipole lies across the antennas and turns with the gripper)."""
    valid = readings.valid
    index = jnp.argmax(valid)
    first = jax.tree.map(lambda x: x[index], readings)
    held = hold_verified(first, fingertips[index], tx[index], rx[index], tolerance)
    return index, jnp.where(jnp.any(valid), held, True)
