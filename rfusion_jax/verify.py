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

Offers `hold_verified` and `any_hold_verified` (a lifted reading), `hold_decided` (an unreadable
hold, from beside the pile), `target_moved` (before a retry) and `reading_changed` (a later
item's tag across an earlier item's lifts).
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

    Args:
      reading: `RangeReading` taken from the lifted wrist (() round_trip in m, valid).
      fingertip: (3,) fingertip centre at that pose (m, world; `envs.search.fingertips`).
      tx: (3,) transmit antenna position at that pose (m).
      rx: (3,) receive antenna position at that pose (m).
      tolerance: largest allowed round-trip difference (m, config retrieval.verify_tolerance).

    Returns:
      () bool, True when the hold is verified ((P,) for P poses along a leading axis).
    """
    expected = round_trip_distance(jnp.asarray(fingertip), jnp.asarray(tx), jnp.asarray(rx))
    return reading.valid & (jnp.abs(reading.round_trip - expected) <= tolerance)


def target_moved(reading: RangeReading, estimate: jax.Array, tx: jax.Array, rx: jax.Array,
                 tolerance: float) -> jax.Array:
    """() bool: the target is no longer where it was localized (§5 Recovering from Errors).

    True when the reading is valid and its round trip differs from the estimate's,
    ‖estimate − tx‖ + ‖estimate − rx‖, by more than `tolerance`. An invalid reading gives no
    evidence of a move.

    Args:
      reading: `RangeReading` taken before a retry (() round_trip in m, valid).
      estimate: (3,) the localized tag position (m, world).
      tx: (3,) transmit antenna position of the reading (m).
      rx: (3,) receive antenna position of the reading (m).
      tolerance: largest round-trip difference still counted as unmoved (m, config
        retrieval.relocalize_tolerance).

    Returns:
      () bool, True when the target has moved ((P,) for P poses along a leading axis).
    """
    predicted = round_trip_distance(jnp.asarray(estimate), jnp.asarray(tx), jnp.asarray(rx))
    return reading.valid & (jnp.abs(reading.round_trip - predicted) > tolerance)


def reading_changed(before: RangeReading, after: RangeReading, tolerance: float) -> jax.Array:
    """() bool: a tag read twice from one pose (same antennas, same yaw) may have moved in
    between (ordered multi-item retrieval: a later item's tag across the lifts of an earlier
    one). True when either reading is invalid (no evidence that it stayed) or their round
    trips differ by more than `tolerance` (the `target_moved` test with the first reading in
    place of an estimate's round trip).

    Args:
      before: `RangeReading` taken first (() round_trip in m, valid).
      after: `RangeReading` taken later from the same pose.
      tolerance: largest round-trip difference still counted as unmoved (m, config
        retrieval.relocalize_tolerance).

    Returns:
      () bool, True when the tag may have moved.
    """
    return ~(before.valid & after.valid) | (
        jnp.abs(after.round_trip - before.round_trip) > tolerance)


def any_hold_verified(readings: RangeReading, fingertip: jax.Array, tx: jax.Array,
                      rx: jax.Array, tolerance: float) -> tuple[jax.Array, jax.Array]:
    """Several readings (leading axis) from one pose: (index, verified). Multipath only
    lengthens a path, so the hold is verified when any valid reading matches the fingertip
    round trip (`hold_verified`); index is the first that does, else the first valid one, else
    0 (the reading to report).

    Args:
      readings: `RangeReading` with (R,) fields, all from the lifted wrist (R: config
        retrieval.verify_readings).
      fingertip: (3,) fingertip centre at that pose (m, world).
      tx: (3,) transmit antenna position (m).
      rx: (3,) receive antenna position (m).
      tolerance: largest allowed round-trip difference (m, config retrieval.verify_tolerance).

    Returns:
      index: () int, the reading to report; verified: () bool.
    """
    ok = jax.vmap(lambda r: hold_verified(r, fingertip, tx, rx, tolerance))(readings)
    index = jnp.where(jnp.any(ok), jnp.argmax(ok), jnp.argmax(readings.valid))
    return index, jnp.any(ok)


def hold_decided(readings: RangeReading, fingertips: jax.Array, tx: jax.Array, rx: jax.Array,
                 tolerance: float) -> tuple[jax.Array, jax.Array]:
    """The hold check from several poses (leading axis: readings, fingertips (P, 3), tx, rx)
    when the lifted reading was invalid: (index, held). The first valid reading decides: held
    when it matches its pose's fingertip round trip (`hold_verified`), not held when the tag
    answers from elsewhere (the pile). With no valid reading the target answers nowhere: held,
    by elimination (its dipole lies across the antennas and turns with the gripper).

    Args:
      readings: `RangeReading` with (P,) fields, one per pose beside the pile.
      fingertips: (P, 3) fingertip centre at each pose (m, world).
      tx: (P, 3) transmit antenna position at each pose (m).
      rx: (P, 3) receive antenna position at each pose (m).
      tolerance: largest allowed round-trip difference (m, config retrieval.verify_tolerance).

    Returns:
      index: () int, the deciding reading (0 when none is valid); held: () bool.
    """
    valid = readings.valid
    index = jnp.argmax(valid)
    first = jax.tree.map(lambda x: x[index], readings)
    held = hold_verified(first, fingertips[index], tx[index], rx[index], tolerance)
    return index, jnp.where(jnp.any(valid), held, True)
