"""Safe files: atomic writes and content checksums, for every file the project saves, and the
repository's own paths.

`write_atomic` writes beside the target, syncs, then renames over it: a crash (even SIGKILL) or
a full disk leaves the previous file as it was. `content_sha256` is the checksum that policies,
GG-CNN weights, training checkpoints and scene banks carry in their header: the sha256 of the
header's own canonical JSON (without the checksum) followed by every array's name, dtype, shape
and bytes, so that a flipped bit anywhere in the content is caught on load.
"""

from __future__ import annotations

import glob
import hashlib
import io
import json
import os
import socket
import struct
import tempfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

# The source checkout: its data/, checkpoints/ and configs/ are the shipped banks, weights and
# configs (an editable install, `pip install -e .`, keeps them in place).
REPO_ROOT = Path(__file__).resolve().parents[1]
CHECKSUM_FIELD = "sha256"


def one_line(text: object, limit: int = 200) -> str:
    """`str(text)` on one line (runs of whitespace, newlines included, become one space), cut
    to `limit` characters: for an error message about a file."""
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[:limit] + "..."


def repo_path(path: str | Path) -> Path:
    """`path` itself if absolute, else under `REPO_ROOT` (config values such as `data/train.npz`
    name shipped files)."""
    path = Path(path)
    return path if path.is_absolute() else REPO_ROOT / path


def repo_relative(path: str | Path) -> str:
    """`path` relative to `REPO_ROOT` where it lies inside it, else as given: what committed
    outputs store, so that they hold no machine's absolute paths."""
    path = Path(path).resolve()
    return str(path.relative_to(REPO_ROOT)) if path.is_relative_to(REPO_ROOT) else str(path)


def git_commit() -> str:
    """The repository's HEAD commit (hex), or '' outside a git checkout (a copy of the tree,
    say): what committed outputs record beside their command."""
    import subprocess
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=REPO_ROOT)
    except OSError:
        return ""
    return out.stdout.strip() if out.returncode == 0 else ""


# The zip format's end-of-central-directory record (APPNOTE.TXT 4.3.16): signature, disk
# numbers, entries on this disk, entries in all, directory size and offset, comment length.
_END_RECORD = struct.Struct("<4s4H2LH")
_END_SIGNATURE = b"PK\x05\x06"


def _declared_entries(path: str | Path) -> int | None:
    """The number of entries a zip's end-of-central-directory record declares (None: no such
    record in the last 64 KiB + 22 bytes, or a ZIP64 archive, which declares 0xFFFF)."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        f.seek(max(0, f.tell() - (_END_RECORD.size + 0xFFFF)))
        tail = f.read()
    at = tail.rfind(_END_SIGNATURE)
    if at < 0 or len(tail) - at < _END_RECORD.size:
        return None
    entries = _END_RECORD.unpack_from(tail, at)[4]
    return None if entries == 0xFFFF else entries


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Every array of an `.npz`, without pickle. Raises FileNotFoundError, or ValueError with
    one line saying why for anything else the archive, zlib or numpy's reader refuses, for a
    member that is not a `.npy` array (numpy hands such a member back as raw bytes), and for a
    central directory that lists fewer entries than the archive declares (zipfile reads a
    corrupted comment length as the entries after it, silently)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
            listed = len(z.zip.infolist())
        declared = _declared_entries(path)
    except FileNotFoundError:
        raise
    except Exception as e:  # zipfile, zlib, numpy's header parser and the OS raise many types
        raise ValueError(f"not a readable .npz ({type(e).__name__}: {one_line(e)})") from None
    if declared is not None and listed != declared:
        raise ValueError(f"not a readable .npz (its directory lists {listed} of the {declared} "
                         "entries it declares)")
    if len(arrays) != listed:
        raise ValueError(f"not a readable .npz ({listed - len(arrays)} member names repeat)")
    for k, v in arrays.items():
        if not isinstance(v, np.ndarray):
            raise ValueError(f"not a readable .npz (member {k!r} is not a .npy array)")
    return arrays


def write_atomic(path: str | Path, data: bytes) -> Path:
    """Writes `data` to a temporary file beside `path`, syncs it, then renames it over `path`.

    A crash leaves either the old file or the new one, never a torn one. A failed write (a full
    disk, no permission) removes the temporary file, leaves the previous `path` unchanged and
    raises an `OSError` whose message names `path` and says so. The temporary file of a writer
    that was killed (it cannot clean up) is removed by the next write of `path` on this host.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(path)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=_temporary_prefix(path) +
                                   f"{os.getpid()}.", suffix=".tmp")
    except OSError as e:
        raise OSError(e.errno, f"cannot write {path}: {e.strerror or e}") from None
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        raise OSError(e.errno, f"cannot write {path}: {e.strerror or e}; the previous file "
                               f"(if any) is unchanged") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_npz_atomic(path: str | Path, arrays: dict) -> None:
    """`arrays` as a compressed `.npz` (no pickle), written with `write_atomic`."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    write_atomic(path, buf.getvalue())


def _temporary_prefix(path: Path) -> str:
    """`.NAME.HOST.`: the temporary files of `path` written on this host (then PID.RANDOM.tmp)."""
    return f".{path.name}.{socket.gethostname()}."


def remove_stale_temporaries(path: str | Path) -> int:
    """Removes the temporary files of `path` left on this host by writers no longer running
    (killed mid-write); returns how many."""
    path = Path(path)
    prefix, removed = _temporary_prefix(path), 0
    for tmp in path.parent.glob(glob.escape(prefix) + "*.tmp"):
        pid = tmp.name[len(prefix):].split(".")[0]
        if pid.isdigit() and not _running(int(pid)):
            tmp.unlink(missing_ok=True)
            removed += 1
    return removed


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def canonical_json(header: Mapping) -> str:
    """The header as the JSON text that is hashed and written (sorted keys, no checksum)."""
    return json.dumps({k: v for k, v in header.items() if k != CHECKSUM_FIELD}, sort_keys=True)


def content_sha256(header: Mapping, arrays: Mapping[str, np.ndarray]) -> str:
    """sha256 (hex) of `header` (its canonical JSON, without the checksum field) and `arrays`
    (name, dtype, shape and bytes of each, in sorted name order)."""
    h = hashlib.sha256(canonical_json(header).encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(np.asarray(arrays[name]))
        h.update(f"\0{name}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def with_checksum(header: Mapping, arrays: Mapping[str, np.ndarray]) -> dict:
    """`header` plus its `CHECKSUM_FIELD` over itself and `arrays`."""
    return {**{k: v for k, v in header.items() if k != CHECKSUM_FIELD},
            CHECKSUM_FIELD: content_sha256(header, arrays)}


def checksum_problem(header: Mapping, arrays: Mapping[str, np.ndarray]) -> str:
    """'' when `header`'s checksum matches its content, else what is wrong (for the caller's
    error, which names the file)."""
    stored = header.get(CHECKSUM_FIELD)
    if not isinstance(stored, str):
        return f"header field {CHECKSUM_FIELD!r} is missing or not a string"
    try:
        actual = content_sha256(header, arrays)
    except (TypeError, ValueError) as e:  # an array or header value that cannot be hashed
        return f"content cannot be checksummed ({e})"
    if actual != stored:
        return (f"content checksum mismatch (header {stored[:12]}..., content {actual[:12]}...):"
                f" the file is corrupt")
    return ""
