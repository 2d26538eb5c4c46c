"""Checkpoints and shipped policies: flax msgpack with a JSON header, written atomically.

A file is one msgpack map {"header": <JSON text>, "state": <flax state dict>}. It is read with
`flax.serialization.msgpack_restore` (no pickle) and checked before use: the format and its
version, the header's `sha256` over the header and every array (format version 2; version 1
files, written before checksums, are read without one), every field the caller expects in the
header (observation size, actions, network, config hash ...), and the shape and dtype of every
array against a template. Anything that does not match raises `CheckpointError` naming the file
and saying what.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import serialization

from rfusion_jax.files import (
    CHECKSUM_FIELD,
    checksum_problem,
    one_line,
    with_checksum,
    write_atomic,
)

FORMAT = "rfusion-jax-checkpoint"
FORMAT_VERSION = 2  # 2: the header carries `sha256` over the header and every array
LEGACY_VERSIONS = (1,)  # read without a checksum: files written before checksums existed


class CheckpointError(ValueError):
    """A checkpoint file is missing, corrupt, truncated or does not match what is expected."""


def save(path: str | Path, tree: Any, header: dict) -> Path:
    """Saves the pytree `tree` (arrays) with `header` (JSON-serializable) at `path`; the header
    gets `sha256` over itself and every array (`rfusion_jax.files.content_sha256`)."""
    state = flat_state(tree)
    header = with_checksum({**header, "format": FORMAT, "format_version": FORMAT_VERSION}, state)
    blob = serialization.msgpack_serialize({"header": json.dumps(header, sort_keys=True),
                                            "state": state})
    write_atomic(Path(path), blob)
    return Path(path)


def read_header(path: str | Path) -> tuple[dict, Any]:
    """(header, raw state dict) of a checkpoint, after the format and checksum checks (the
    returned header has no `sha256`)."""
    path = Path(path)
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such checkpoint") from None
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read ({e.strerror or e})") from None
    try:
        raw = serialization.msgpack_restore(blob)
    except Exception as e:  # msgpack raises several types on truncated or corrupt input
        raise CheckpointError(f"{path}: corrupt or truncated checkpoint ({type(e).__name__}: "
                              f"{one_line(e)})") from None
    if not isinstance(raw, dict) or set(raw) != {"header", "state"}:
        raise CheckpointError(f"{path}: not an rfusion-jax checkpoint (no header and state)")
    try:
        header = json.loads(raw["header"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: unreadable header ({one_line(e)})") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{path}: the header is not a JSON object")
    if header.get("format") != FORMAT:
        raise CheckpointError(f"{path}: header field 'format' is {header.get('format')!r}, "
                              f"expected {FORMAT!r}")
    version = header.get("format_version")
    if version != FORMAT_VERSION and version not in LEGACY_VERSIONS:
        raise CheckpointError(f"{path}: header field 'format_version' is {version!r}, this "
                              f"code reads {FORMAT_VERSION} (and "
                              f"{', '.join(map(str, LEGACY_VERSIONS))} without a checksum)")
    state = raw["state"]
    if not isinstance(state, dict) or not all(isinstance(v, (np.ndarray, np.generic))
                                              for v in state.values()):
        raise CheckpointError(f"{path}: the state is not a mapping of arrays")
    if version == FORMAT_VERSION or CHECKSUM_FIELD in header:
        why = checksum_problem(header, state)
        if why:
            raise CheckpointError(f"{path}: {why}")
    return {k: v for k, v in header.items() if k != CHECKSUM_FIELD}, state


def check_header(path: str | Path, header: dict, expect: dict | None) -> None:
    """Raises `CheckpointError` naming the first field of `expect` that `header` (read from
    `path`) does not hold with the expected value."""
    for field, value in (expect or {}).items():
        if header.get(field) != value:
            raise CheckpointError(f"{path}: header field {field!r} is {header.get(field)!r}, "
                                  f"expected {value!r}")


def load(path: str | Path, template: Any, expect: dict | None = None) -> tuple[Any, dict]:
    """Restores a checkpoint onto `template` (a pytree of arrays of the expected shapes).

    Args:
      path: the file.
      template: the pytree the state must match, leaf for leaf in shape and dtype.
      expect: header fields that must equal the given values (e.g. {"obs_size": 16}).

    Returns:
      (tree, header). Raises `CheckpointError` naming the first mismatch.
    """
    return restore(path, *read_header(path), template, expect)


def restore(path: str | Path, header: dict, state: dict, template: Any,
            expect: dict | None = None) -> tuple[Any, dict]:
    """`load` of a checkpoint already read (`read_header(path)` gave `header`, `state`), for
    callers that look at its header first: the file is read and checked once."""
    check_header(path, header, expect)
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)  # shapes only: no fetch
    want = {jax.tree_util.keystr(p): x for p, x in flat}
    missing, extra = sorted(set(want) - set(state)), sorted(set(state) - set(want))
    if missing or extra:
        raise CheckpointError(f"{path}: arrays missing {missing[:5]}, unexpected {extra[:5]}")
    for name, w in want.items():
        g, shape, dtype = np.asarray(state[name]), tuple(np.shape(w)), np.dtype(w.dtype)
        if g.shape != shape or g.dtype != dtype:
            raise CheckpointError(f"{path}: '{name}' has shape {g.shape} {g.dtype}, expected "
                                  f"{shape} {dtype}")
    return jax.tree_util.tree_unflatten(treedef, [state[n] for n in want]), header


def flat_state(tree: Any) -> dict[str, np.ndarray]:
    """{key path: numpy array} for every leaf, in flattening order (any registered pytree)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(jax.device_get(tree))
    return {jax.tree_util.keystr(p): np.asarray(x) for p, x in flat}
