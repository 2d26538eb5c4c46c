"""Shared pieces of the reliability tests (issue 20): byte corruptions as hypothesis strategies,
and the check that a loader either returns intact content or refuses with the project's own
error naming the file."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from hypothesis import strategies as st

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
    """Writes `OUTCOMES` as JSON lines to `path` (when given: the counts for the issue's note)."""
    if path:
        import json
        with open(path, "a") as f:
            for (loader, kind, outcome), n in sorted(OUTCOMES.items()):
                f.write(json.dumps({"loader": loader, "variant": kind, "outcome": outcome,
                                    "count": n}) + "\n")
