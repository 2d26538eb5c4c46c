"""Range-based checks of the retrieval loop (§5): what the simulated loop and the robot share.

Grasping Verification: an item held in the gripper sits at the fingertips, close to the wrist
antennas, so a held target reads a round trip close to the antenna-to-fingertip round trip.
Recovering from Errors: before a retry the robot ranges again from above the estimate; a round
trip far from the one the estimate predicts means the target has moved and calls for another
localization round. When the held item's own tag cannot be read (its dipole fixed across the
antennas' polarization: rotating the gripper turns the item with it, so §4.3's rotation cannot
help), the robot ranges from the pre-grasp pose instead: a target no longer found at its
estimate (`target_absent`) is the one in the gripper.

All are written for one reading and take arrays (jittable, vmappable, numpy-friendly).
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


def target_absent(reading: RangeReading, estimate: jax.Array, tx: jax.Array, rx: jax.Array,
                  tolerance: float) -> jax.Array:
    """() bool: the target does not answer at its estimate: the reading is invalid, or it is
    valid and `target_moved`. Used to verify a hold whose own reading was invalid (§5)."""
    return ~reading.valid | target_moved(reading, estimate, tx, rx, tolerance)
