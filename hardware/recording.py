"""Session recordings: one JSON-lines file per run, appended, flushed and synced per event.

The first line is the header (format, version, the resolved config, the policy's file hash,
seed, robot); every later line is one event (with `wall`, the host's clock, for people): a
device call with its arguments and its result (or error), a decision of the policy, a planned
command, the outcome. Arrays are stored as
zlib-compressed base64 of their bytes with dtype and shape, so they read back bit for bit,
without pickle. A crash can leave at most a torn last line, which `read_session` drops.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from rfusion_jax.files import one_line

SESSION_FORMAT = "rfusion-jax-session"
SESSION_VERSION = 1


class SessionError(ValueError):
    """A session file is missing, not a session, or of another version."""


def encode(x: Any) -> Any:
    """JSON-ready form of numbers, arrays, dataclasses, lists and dicts (see `decode`)."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {"__type__": type(x).__name__,
                **{f.name: encode(getattr(x, f.name)) for f in dataclasses.fields(x)}}
    if isinstance(x, np.ndarray) or hasattr(x, "__jax_array__") or type(x).__module__.startswith(
            "jax"):
        a = np.ascontiguousarray(np.asarray(x))
        return {"__array__": a.dtype.str, "shape": list(a.shape),
                "data": base64.b64encode(zlib.compress(a.tobytes(), 1)).decode()}
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, dict):
        return {k: encode(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [encode(v) for v in x]
    return x


def decode(x: Any, types: dict[str, type] | None = None) -> Any:
    """Inverse of `encode`; dataclasses are rebuilt from `types` (name -> class)."""
    if isinstance(x, dict):
        if "__array__" in x:
            raw = zlib.decompress(base64.b64decode(x["data"]))
            return np.frombuffer(raw, np.dtype(x["__array__"])).reshape(x["shape"]).copy()
        if "__type__" in x:
            cls = (types or {}).get(x["__type__"])
            if cls is None:
                raise SessionError(f"unknown recorded type {x['__type__']!r}")
            return cls(**{k: decode(v, types) for k, v in x.items() if k != "__type__"})
        return {k: decode(v, types) for k, v in x.items()}
    if isinstance(x, list):
        return [decode(v, types) for v in x]
    return x


class Recorder:
    """Appends events to a new session file; each is flushed and fsynced before returning."""

    def __init__(self, path: str | Path, header: dict):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "x", encoding="utf-8")  # one file per run, never reused
        self.write("header", format=SESSION_FORMAT, version=SESSION_VERSION, **header)

    def write(self, kind: str, **fields: Any) -> None:
        event = {"kind": kind, "wall": round(time.time(), 3), **encode(fields)}
        self._file.write(json.dumps(event) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()


class MemoryRecorder:
    """A Recorder that keeps events in memory (replay records its own run there)."""

    def __init__(self):
        self.path = None
        self.events: list[dict] = []

    def write(self, kind: str, **fields: Any) -> None:
        self.events.append(json.loads(json.dumps({"kind": kind, **encode(fields)})))

    def close(self) -> None:
        pass


def read_session(path: str | Path) -> tuple[dict, list[dict]]:
    """(header, events) of a session file, checking its format, version and every event.

    A torn last line (the run died while writing it) is dropped: the session is read up to its
    last complete event. Anything else that is not what `Recorder` writes (bytes that are not
    UTF-8, a line that is not a JSON object with a string `kind`, an array that does not decode)
    raises `SessionError` naming the file and the line.
    """
    path = Path(path)
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        raise SessionError(f"{path}: no such session file") from None
    except OSError as e:
        raise SessionError(f"{path}: cannot read it ({e.strerror or e})") from None
    lines = blob.split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()  # the file ends with a complete line
    events = []
    for i, line in enumerate(lines):
        try:
            event = json.loads(line.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            if i == len(lines) - 1:  # a torn last line: the run died while writing it
                break
            raise SessionError(f"{path}: line {i + 1} is not a JSON line of UTF-8 text") from None
        why = event_problem(event)
        if why:
            raise SessionError(f"{path}: line {i + 1}: {why}")
        events.append(event)
    if not events or events[0].get("kind") != "header":
        raise SessionError(f"{path}: no session header on the first line")
    header = events[0]
    if header.get("format") != SESSION_FORMAT:
        raise SessionError(f"{path}: header field 'format' is {header.get('format')!r}, "
                           f"expected {SESSION_FORMAT!r}")
    if header.get("version") != SESSION_VERSION:
        raise SessionError(f"{path}: header field 'version' is {header.get('version')!r}, "
                           f"this code reads {SESSION_VERSION}")
    return header, events[1:]


def event_problem(event: Any) -> str:
    """'' when `event` is shaped as `Recorder` writes it (a JSON object with a string `kind`,
    every recorded array decodable), else what is wrong."""
    if not isinstance(event, dict) or not isinstance(event.get("kind"), str):
        return "not an event (a JSON object with a string 'kind')"
    return _arrays_problem(event)


def _arrays_problem(x: Any) -> str:
    """'' when every recorded array inside `x` decodes to its dtype and shape."""
    if isinstance(x, dict):
        if "__array__" in x:
            try:
                decode(x)
            except Exception as e:  # base64, zlib, dtype and reshape errors alike
                return f"a recorded array does not decode ({type(e).__name__}: {one_line(e)})"
            return ""
        x = list(x.values())
    if isinstance(x, list):
        for v in x:
            why = _arrays_problem(v)
            if why:
                return why
    return ""
