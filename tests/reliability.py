"""Shared pieces of the reliability tests (issue 20): byte corruptions as hypothesis strategies,
and the check that a loader either returns intact content or refuses with the project's own
error naming the file."""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from pathlib import Path

import numpy as np
from hypothesis import strategies as st

from agents.checkpoint import save
from envs.scenes import load_bank, save_bank
from hardware.recording import Recorder
from rfusion_jax.files import write_atomic, write_npz_atomic

ROOT = Path(__file__).resolve().parents[1]
BANK = ROOT / "data" / "eval_los_scattered.npz"

# A corruption: (kind, parameters), applied by `corrupt` to any file's bytes. Positions are
# fractions of the length, so one strategy serves every file.
_at = st.floats(0.0, 1.0, allow_nan=False)
CORRUPTIONS = st.one_of(
    st.tuples(st.just("truncate"), _at),
    st.tuples(st.just("flip"), st.lists(st.tuples(_at, st.integers(0, 7)), min_size=1,
                                         max_size=8)),
    st.tuples(st.just("zero"), st.tuples(_at, st.integers(1, 512))),
    st.tuples(st.just("append"), st.binary(min_size=1, max_size=64)),
)


def corrupt(data: bytes, corruption) -> bytes:
    """`data` truncated, with bits flipped, with a span zeroed or with bytes appended."""
    kind, p = corruption
    n = len(data)
    if kind == "truncate":
        return data[: min(int(p * n), n - 1)]
    if kind == "flip":
        out = bytearray(data)
        for at, bit in p:
            out[min(int(at * n), n - 1)] ^= 1 << bit
        return bytes(out)
    if kind == "zero":
        start = min(int(p[0] * n), n - 1)
        return data[:start] + bytes(min(p[1], n - start)) + data[start + p[1]:]
    if kind == "append":
        return data + p
    raise ValueError(kind)


def loads_intact_or_refuses(load, path: Path, error: type, intact) -> str:
    """'intact' when `load(path)` returns content that `intact` accepts, 'refused' when it
    raises `error` with a one-line message naming `path`; anything else fails the test."""
    try:
        got = load(path)
    except error as e:
        message = str(e)
        assert str(path) in message, f"the error does not name the file: {message}"
        assert "\n" not in message, f"the error is not one line: {message!r}"
        return "refused"
    assert intact(got), f"{path} loaded, but its content changed"
    return "intact"


OUTCOMES: Counter = Counter()  # (loader, corruption kind, outcome) -> variants, for the report


def dump_outcomes(path: str | None) -> None:
    """Appends `OUTCOMES` as JSON lines to `path` (when given: the counts for the issue's
    note), then clears them, so that each test module writes its own."""
    if path:
        with open(path, "a") as f:
            for (loader, kind, outcome), n in sorted(OUTCOMES.items()):
                f.write(json.dumps({"loader": loader, "variant": kind, "outcome": outcome,
                                    "count": n}) + "\n")
    OUTCOMES.clear()


# --- the writers, each writing versions 1, 2, ... of its file until killed ---------------------
# Version i is a function of i alone, so the file left behind can be checked bit for bit.

def checkpoint_version(i: int) -> dict:
    return {"w": np.full((128, 256), i, np.float32), "iteration": np.int32(i)}


def write_checkpoints(path, ready):
    for i in range(1, 10**9):
        save(path, checkpoint_version(i), {"kind": "train-state", "iteration": i})
        ready.set()


def bank_version(bank, i: int):
    return dataclasses.replace(bank, attempts=np.full_like(bank.attempts, i))


def write_banks(path, ready):
    bank = load_bank(BANK)
    for i in range(1, 10**9):
        save_bank(bank_version(bank, i), path)
        ready.set()


def eval_version(i: int):
    summary = {"iteration": i, "methods": {"rfusion": {"n": i, "errors": [0.01 * i] * 400}}}
    return summary, {"rfusion.error": np.full(5000, i, np.float32)}


def write_eval_outputs(out, ready):
    for i in range(1, 10**9):
        summary, arrays = eval_version(i)
        write_atomic(Path(out) / "summary.json", json.dumps(summary).encode())
        write_npz_atomic(Path(out) / "episodes.npz", arrays)
        ready.set()


def recording_event(i: int) -> dict:
    """Event i: a 256 x 256 depth image of noise (too large to compress, so lines are long)."""
    return {"index": i, "depth": np.random.default_rng(i).random((256, 256), np.float32)}


def write_recording(path, ready):
    rec = Recorder(path, {"seed": 0})
    for i in range(10**9):
        rec.write("call", **recording_event(i))
        ready.set()
