"""Fuzzed loaders (issue 20, item 1): every loader, fed a corrupted file (truncated, bits
flipped, a span zeroed, bytes appended), a valid container of wrong dtypes or shapes, or a
valid file of another kind, either returns the original content intact or raises the project's
own error naming the file on one line; the command line prints that line and exits non-zero."""

import io
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from reliability import CORRUPTIONS, OUTCOMES, corrupt, dump_outcomes, loads_intact_or_refuses

import rfusion_cli
from agents.checkpoint import CheckpointError, load, save
from agents.evaluation.report import (
    ReportError,
    read_retrieval_episodes,
    render_report,
    retrieval_rows,
)
from agents.grasping.ggcnn import load_ggcnn
from agents.search.dqn import load_policy
from envs.scenes import BANK_ARRAYS, BankError, load_bank
from hardware.recording import Recorder, SessionError, encode, read_session
from rfusion_jax.config import ConfigError, load_config, to_dict
from rfusion_jax.files import read_npz, with_checksum

ROOT = Path(__file__).resolve().parents[1]
POLICY = ROOT / "checkpoints" / "policy.msgpack"
GGCNN = ROOT / "checkpoints" / "ggcnn.msgpack"
BANK = ROOT / "data" / "eval_los_scattered.npz"
SMOKE = ROOT / "configs" / "smoke.yaml"
RESULTS = ROOT / "docs" / "results"
FUZZ = settings(max_examples=40, deadline=None, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


@pytest.fixture(scope="module", autouse=True)
def outcome_counts():
    """Set RFUSION_RELIABILITY_COUNTS=FILE to get the variants tried per loader and outcome."""
    yield
    dump_outcomes(os.environ.get("RFUSION_RELIABILITY_COUNTS"))


def _leaves_equal(a: dict, b: dict) -> bool:
    """Same names, and each array bit for bit (dtype, shape and bytes: NaN equals itself)."""
    def same(x, y):
        x, y = np.asarray(x), np.asarray(y)
        return x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
    return set(a) == set(b) and all(same(a[k], b[k]) for k in a)


def _flat(tree) -> dict:
    import jax
    return {jax.tree_util.keystr(p): np.asarray(x)
            for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _fuzz(tmp_path, name: str, original: bytes, corruption, loader: str, load_fn, error,
          intact) -> None:
    path = tmp_path / name
    path.write_bytes(corrupt(original, corruption))
    outcome = loads_intact_or_refuses(load_fn, path, error, intact)
    OUTCOMES[loader, corruption[0], outcome] += 1


# --- policies, GG-CNN weights, training checkpoints -------------------------------------------

@pytest.fixture(scope="module")
def policy():
    cfg, _, params, header = load_policy(POLICY)
    return POLICY.read_bytes(), to_dict(cfg), _flat(params), header


@FUZZ
@given(corruption=CORRUPTIONS)
def test_corrupted_policy_loads_intact_or_raises_checkpoint_error(tmp_path, policy, corruption):
    blob, cfg, params, header = policy

    def intact(got):
        return to_dict(got[0]) == cfg and _leaves_equal(_flat(got[2]), params) and \
            got[3] == header
    _fuzz(tmp_path, "policy.msgpack", blob, corruption, "policy", load_policy,
          CheckpointError, intact)


@pytest.fixture(scope="module")
def ggcnn():
    _, params, header = load_ggcnn(GGCNN)
    return GGCNN.read_bytes(), _flat(params), header


@FUZZ
@given(corruption=CORRUPTIONS)
def test_corrupted_ggcnn_weights_load_intact_or_raise_checkpoint_error(tmp_path, ggcnn,
                                                                       corruption):
    blob, params, header = ggcnn
    _fuzz(tmp_path, "ggcnn.msgpack", blob, corruption, "ggcnn", load_ggcnn, CheckpointError,
          lambda got: _leaves_equal(_flat(got[1]), params) and got[2] == header)


# The shape of `agents.search.trainer`'s loop state: float, integer, PRNG-key and boolean leaves.
TRAIN_STATE = {"params": {"w": np.linspace(-1, 1, 96, dtype=np.float32).reshape(8, 12),
                          "b": np.arange(12, dtype=np.float32)},
               "iteration": np.int32(10), "key": np.array([0, 42], np.uint32),
               "buffer": {"obs": np.arange(320, dtype=np.float32).reshape(20, 16),
                          "done": np.arange(20) % 3 == 0}}
TRAIN_HEADER = {"kind": "train-state", "config_hash": "0123456789abcdef", "iteration": 10}


@pytest.fixture(scope="module")
def train_checkpoint(tmp_path_factory):
    path = save(tmp_path_factory.mktemp("ckpt") / "checkpoint.msgpack", TRAIN_STATE,
                TRAIN_HEADER)
    return path.read_bytes()


def _resume_load(path):  # what `agents.search.trainer.run_training(resume=True)` calls
    return load(path, TRAIN_STATE, expect={"kind": "train-state",
                                           "config_hash": TRAIN_HEADER["config_hash"]})


@FUZZ
@given(corruption=CORRUPTIONS)
def test_corrupted_training_checkpoint_resumes_intact_or_raises_checkpoint_error(
        tmp_path, train_checkpoint, corruption):
    want = _flat(TRAIN_STATE)
    _fuzz(tmp_path, "checkpoint.msgpack", train_checkpoint, corruption, "checkpoint",
          _resume_load, CheckpointError,
          lambda got: _leaves_equal(_flat(got[0]), want) and
          {k: got[1][k] for k in TRAIN_HEADER} == TRAIN_HEADER)


@pytest.mark.parametrize("change, match", [
    (lambda s: {**s, "iteration": np.int64(10)}, "'\\['iteration'\\]' has shape"),
    (lambda s: {**s, "key": np.array([0, 42, 7], np.uint32)}, "'\\['key'\\]' has shape"),
    (lambda s: {**s, "params": {"w": s["params"]["w"]}}, "arrays missing"),
])
def test_checkpoint_of_wrong_dtypes_or_shapes_is_refused_naming_the_array(tmp_path, change,
                                                                          match):
    path = save(tmp_path / "checkpoint.msgpack", change(TRAIN_STATE), TRAIN_HEADER)
    with pytest.raises(CheckpointError, match=match) as e:
        _resume_load(path)
    assert str(path) in str(e.value)


def test_checksum_catches_a_flip_that_msgpack_alone_would_load(tmp_path, policy):
    """The issue's case: one flipped bit inside a weight still parses; only the checksum
    refuses it."""
    blob = bytearray(policy[0])
    blob[len(blob) // 2] ^= 0x10  # well inside the float32 weights
    path = tmp_path / "policy.msgpack"
    path.write_bytes(bytes(blob))
    from flax import serialization
    serialization.msgpack_restore(bytes(blob))  # the container itself is still valid
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_policy(path)


# --- scene banks -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def bank():
    b = load_bank(BANK)
    return BANK.read_bytes(), b.header, {k: getattr(b, k) for k in BANK_ARRAYS}


@FUZZ
@given(corruption=CORRUPTIONS)
def test_corrupted_bank_loads_intact_or_raises_bank_error(tmp_path, bank, corruption):
    blob, header, arrays = bank
    _fuzz(tmp_path, "bank.npz", blob, corruption, "bank", load_bank, BankError,
          lambda got: got.header == header and
          _leaves_equal({k: getattr(got, k) for k in BANK_ARRAYS}, arrays))


def _resave(path, header, arrays):
    """A bank container with a valid checksum over whatever `arrays` hold."""
    header = with_checksum(header, arrays)
    np.savez(path, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **arrays)
    return path


@pytest.mark.parametrize("change, field", [
    (lambda a: {**a, "pos": a["pos"].astype(np.float64)}, "pos"),
    (lambda a: {**a, "rot": a["rot"][:, :, :2]}, "rot"),
    (lambda a: {**a, "active": a["active"].astype(np.int8)}, "active"),
    (lambda a: {**a, "size": np.full_like(a["size"], np.nan)}, "size"),
])
def test_bank_of_wrong_dtypes_or_shapes_is_refused_naming_the_field(tmp_path, bank, change,
                                                                    field):
    _, header, arrays = bank
    path = _resave(tmp_path / "bank.npz", header, change(dict(arrays)))
    with pytest.raises(BankError, match=f"field '{field}'") as e:
        load_bank(path)
    assert str(path) in str(e.value)


# --- configs -----------------------------------------------------------------------------------

@FUZZ
@given(corruption=CORRUPTIONS)
def test_corrupted_config_loads_or_raises_config_error_naming_the_file(tmp_path, corruption):
    """A config has no checksum: a flipped digit is a valid other value. What must hold is
    that it loads (validated) or stops with one line naming the file."""
    path = tmp_path / "smoke.yaml"
    path.write_bytes(corrupt(SMOKE.read_bytes(), corruption))
    try:
        load_config(path)
        outcome = "loaded"
    except ConfigError as e:
        assert str(path) in str(e) and "\n" not in str(e), str(e)
        outcome = "refused"
    OUTCOMES["config", corruption[0], outcome] += 1


def test_config_error_names_the_file_or_set_each_key_came_from(tmp_path):
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text("train:\n  iterations: 5\n  batch_size: 8\n")
    b.write_text("train:\n  batch_size: -2\n")
    with pytest.raises(ConfigError, match=f"train.batch_size.*set in {b}"):
        load_config([a, b])
    assert load_config([b, a]).train.batch_size == 8  # later files win, key by key
    assert load_config([b, a]).train.iterations == 5
    with pytest.raises(ConfigError, match="set in --set train.iterations=-1"):
        load_config([a, b], ["train.batch_size=4", "train.iterations=-1"])
    c = tmp_path / "c.yaml"
    c.write_text("train:\n  iterations: 2020-01-01\n")  # a YAML date, not a number
    with pytest.raises(ConfigError, match=f"train.iterations.*set in {c}"):
        load_config([a, c])


@pytest.mark.parametrize("text, why", [
    (b"train:\n  iterations: 5\xff\n", "not UTF-8"),
    (b"train: [1, 2\n", "not valid YAML"),
    (b"- 1\n- 2\n", "must be a mapping"),
    (b"\x00\x01", "not valid YAML"),
])
def test_unreadable_config_file_is_named_on_one_line(tmp_path, text, why):
    path = tmp_path / "bad.yaml"
    path.write_bytes(text)
    with pytest.raises(ConfigError, match=why) as e:
        load_config([SMOKE, path])
    assert str(path) in str(e.value) and "\n" not in str(e.value)


# --- session recordings ------------------------------------------------------------------------

SESSION_EVENTS = [("call", {"device": "camera", "method": "read", "args": [],
                            "result": {"depth": np.linspace(0, 1, 35, dtype=np.float32)
                                       .reshape(5, 7)}, "now": 1.5}),
                  ("decision", {"vantage_point": 1, "wrist": np.array([0.1, -0.2, 0.4])}),
                  ("call", {"device": "arm", "method": "move_linear",
                            "args": [np.array([0.1, 0.0, 0.4]), 0.1], "result": None,
                            "now": 2.0}),
                  ("outcome", {"status": "localized", "vantage_points": 1})]


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    path = tmp_path_factory.mktemp("session") / "s.jsonl"
    rec = Recorder(path, {"seed": 0, "robot": "sim"})
    for kind, fields in SESSION_EVENTS:
        rec.write(kind, **fields)
    rec.close()
    return path.read_bytes(), read_session(path)


def _strip(events):
    return [{k: v for k, v in e.items() if k != "wall"} for e in events]


@FUZZ
@given(corruption=CORRUPTIONS)
def test_corrupted_session_reads_a_prefix_or_raises_session_error(tmp_path, session,
                                                                  corruption):
    """Truncated or with junk appended, a session reads up to its last complete event;
    flipped or zeroed bytes are refused or (a JSON value changed in place: a recording has no
    checksum) read as other values, never with another error."""
    blob, (header, events) = session
    path = tmp_path / "s.jsonl"
    path.write_bytes(corrupt(blob, corruption))
    try:
        got_header, got = read_session(path)
    except SessionError as e:
        assert str(path) in str(e) and "\n" not in str(e), str(e)
        OUTCOMES["session", corruption[0], "refused"] += 1
        return
    if corruption[0] in ("truncate", "append"):
        assert got_header == header and _strip(got) == _strip(events[:len(got)])
    same = got_header == header and _strip(got) == _strip(events)
    OUTCOMES["session", corruption[0], "intact" if same else
             "prefix" if _strip(got) == _strip(events[:len(got)]) else "changed"] += 1


def test_session_with_an_undecodable_array_is_refused_naming_the_line(tmp_path, session):
    lines = session[0].decode().splitlines()
    event = json.loads(lines[1])
    event["result"]["depth"]["shape"] = [6, 7]  # 35 values do not make 6 x 7
    lines[1] = json.dumps(event)
    path = tmp_path / "s.jsonl"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(SessionError, match="line 2: a recorded array does not decode"):
        read_session(path)
    event["result"]["depth"] = encode(np.array([1.0]))
    event["result"]["depth"]["__array__"] = "|O"  # objects: never unpickled
    lines[1] = json.dumps(event)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(SessionError, match="line 2"):
        read_session(path)


# --- results for the report --------------------------------------------------------------------

@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    for name in ("summary.json", "report.json", "table1.json", "retrieval/episodes.npz",
                 "channel/summary.json", "channel/report.json"):  # the compared model's
        (out / name).parent.mkdir(exist_ok=True)
        shutil.copy(RESULTS / name, out / name)
    return out, render_report(out), read_retrieval_episodes(out / "retrieval" / "episodes.npz")


@FUZZ
@given(corruption=CORRUPTIONS, name=st.sampled_from(["summary.json", "report.json",
                                                     "table1.json"]))
# CI drew it (stop 30): "median_travel_m" of the ordered retrieval became "median_trawel_m"
@example(corruption=("flip", [(0.75, 0)]), name="summary.json")
def test_corrupted_results_json_renders_or_raises_report_error(tmp_path, results, corruption,
                                                               name):
    """JSON results have no checksum: a changed digit renders as another number; what must
    hold is that the report renders or stops with one line naming the file."""
    src, _, _ = results
    out = tmp_path / "r"
    shutil.copytree(src, out, dirs_exist_ok=True)
    (out / name).write_bytes(corrupt((src / name).read_bytes(), corruption))
    try:
        render_report(out)
        outcome = "loaded"
    except ReportError as e:
        assert str(out / name) in str(e) and "\n" not in str(e), str(e)
        outcome = "refused"
    OUTCOMES[name, corruption[0], outcome] += 1


def _leaf_paths(value, at=()):
    """The key paths of every dict entry under `value` (lists: their first element)."""
    if isinstance(value, list) and value:
        yield from _leaf_paths(value[0], (*at, 0))
    elif isinstance(value, dict):
        for k, v in value.items():
            yield (*at, k)
            yield from _leaf_paths(v, (*at, k))


@pytest.mark.parametrize("name", ["summary.json", "report.json", "channel/summary.json",
                                  "channel/report.json"])
def test_every_field_the_report_reads_is_checked_when_it_is_missing(tmp_path, results, name):
    """Each key of the shipped results, dropped in turn, gives a report (a key the report
    does not read, or one whose section it leaves out) or `ReportError` naming the file and the
    field, never another exception: the optional sections (the ranging model's, the bar per
    category, the retrieval's source, the ordered retrieval) are checked as the rest is."""
    src, _, _ = results
    original = json.loads((src / name).read_text())
    refused = 0
    for path in _leaf_paths(original):
        data = json.loads(json.dumps(original))
        parent = data
        for k in path[:-1]:
            parent = parent[k]
        del parent[path[-1]]
        out = tmp_path / "_".join(map(str, path))
        shutil.copytree(src, out)
        (out / name).write_text(json.dumps(data))
        try:
            render_report(out)
        except ReportError as e:
            assert str(out / name) in str(e) and f"{path[-1]}' is missing" in str(e), str(e)
            refused += 1
    assert refused > 20


@FUZZ
@given(corruption=CORRUPTIONS)
@example(corruption=("zero", (0.7262546578127324, 14)))  # a fresh clone's CI-like run drew it
def test_corrupted_episodes_npz_reads_intact_or_raises_report_error(tmp_path, results,
                                                                    corruption):
    src, _, arrays = results
    _fuzz(tmp_path, "episodes.npz", (src / "retrieval" / "episodes.npz").read_bytes(),
          corruption, "episodes.npz", read_retrieval_episodes, ReportError,
          lambda got: _leaves_equal(got, arrays))


def test_an_npz_member_that_is_not_an_array_is_refused_naming_it(tmp_path):
    """numpy's `load` hands back a member without the .npy format as raw bytes; `read_npz`
    refuses it, so no loader meets a `bytes` where it expects an array."""
    import zipfile
    path = tmp_path / "odd.npz"
    np.savez(path, good=np.arange(3))
    with zipfile.ZipFile(path, "a") as z:
        z.writestr("notes", b"not an array")
    with pytest.raises(ValueError, match="member 'notes' is not a .npy array"):
        read_npz(path)


def test_an_npz_whose_directory_lost_entries_is_refused(tmp_path):
    """A flipped bit in a central-directory entry's comment length (APPNOTE.TXT 4.3.12) makes
    zipfile read the entries after it as that comment and list fewer members, without an
    error (a fuzzed retrieval episodes.npz lost 3 to 42 of its 180 arrays so); `read_npz`
    counts them against the end record's total, and refuses a repeated member name."""
    import struct
    import zipfile
    path = tmp_path / "e.npz"
    np.savez(path, **{f"a{i}": np.arange(i + 1) for i in range(4)})
    assert set(read_npz(path)) == {"a0", "a1", "a2", "a3"}
    data = bytearray(path.read_bytes())
    first = data.index(b"PK\x01\x02")  # the first central-directory entry; comment length at 32
    struct.pack_into("<H", data, first + 32, 0x2000)
    (tmp_path / "lost.npz").write_bytes(bytes(data))
    with zipfile.ZipFile(tmp_path / "lost.npz") as z:
        assert len(z.namelist()) == 1  # what zipfile itself makes of it
    with pytest.raises(ValueError, match="lists 1 of the 4 entries it declares"):
        read_npz(tmp_path / "lost.npz")
    other = io.BytesIO()
    np.save(other, np.arange(7))
    with pytest.warns(UserWarning, match="Duplicate name"), zipfile.ZipFile(path, "a") as z:
        z.writestr("a0.npy", other.getvalue())  # which of the two would a0 be?
    with pytest.raises(ValueError, match="1 member names repeat"):
        read_npz(path)


def test_summary_of_wrong_types_is_refused_naming_the_field(tmp_path, results):
    src, _, _ = results
    shutil.copytree(src, tmp_path / "r")
    summary = json.loads((src / "summary.json").read_text())
    summary["methods"]["rfusion"]["n"] = "250"
    (tmp_path / "r" / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(ReportError, match="field 'methods.rfusion.n' is str"):
        render_report(tmp_path / "r")


# --- a valid file of another kind --------------------------------------------------------------

@pytest.fixture(scope="module")
def files_of_each_kind(session, tmp_path_factory):
    d = tmp_path_factory.mktemp("kinds")
    (d / "session.jsonl").write_bytes(session[0])
    return {"policy": POLICY, "ggcnn": GGCNN, "bank": BANK, "config": SMOKE,
            "session": d / "session.jsonl", "summary": RESULTS / "summary.json",
            "episodes": RESULTS / "retrieval" / "episodes.npz"}


LOADERS = {"policy": (load_policy, CheckpointError), "ggcnn": (load_ggcnn, CheckpointError),
           "bank": (load_bank, BankError), "config": (load_config, ConfigError),
           "session": (read_session, SessionError),
           "summary": (lambda p: render_report(p.parent), ReportError),
           "episodes": (lambda p: retrieval_rows(p.parent), ReportError)}


@pytest.mark.parametrize("loader", sorted(LOADERS))
def test_a_valid_file_of_another_kind_is_refused_naming_the_file(tmp_path, files_of_each_kind,
                                                                 loader):
    load_fn, error = LOADERS[loader]
    names = {"summary": "summary.json", "episodes": "episodes.npz"}
    for kind, src in files_of_each_kind.items():
        if kind == loader:
            continue
        path = tmp_path / kind / names.get(loader, src.name)
        path.parent.mkdir(exist_ok=True)
        shutil.copy(src, path)
        with pytest.raises(error) as e:
            load_fn(path)
        assert str(path) in str(e.value) and "\n" not in str(e.value), (kind, str(e.value))
        OUTCOMES[loader, f"a {kind} file", "refused"] += 1


# --- the command line --------------------------------------------------------------------------

@pytest.mark.parametrize("argv, bad", [
    (["config", "--config", "{bad}"], "smoke.yaml"),
    (["replay", "{bad}"], "session.jsonl"),
    (["eval", "--policy", "{bad}", "--out", "{tmp}"], "policy.msgpack"),
])
def test_cli_prints_one_line_naming_the_corrupt_file_and_exits_non_zero(tmp_path, capsys,
                                                                        session, argv, bad):
    src = {"smoke.yaml": SMOKE.read_bytes(), "session.jsonl": session[0],
           "policy.msgpack": POLICY.read_bytes()}[bad]
    path = tmp_path / bad
    path.write_bytes(corrupt(src, ("flip", [(0.5, 3), (0.0, 7)])))
    code = rfusion_cli.main([a.format(bad=path, tmp=tmp_path / "out") for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and str(path) in err[0], err


def test_cli_names_the_config_file_a_bad_key_came_from_among_several(tmp_path, capsys):
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text("train:\n  iterations: 5\n")
    b.write_text("train:\n  batch_size: 0\n")
    code = rfusion_cli.main(["config", "--config", str(a), "--config", str(b), "--set",
                             "train.iterations=7"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "train.batch_size" in err[0] and str(b) in err[0]


def test_no_loader_can_unpickle():
    """No module imports pickle, and every np.load passes allow_pickle=False."""
    import re
    for package in ("rfusion_jax", "envs", "agents", "hardware", "benchmarks"):
        for path in (ROOT / package).glob("*.py"):
            text = path.read_text()
            assert not re.search(r"^\s*(import|from)\s+(c?pickle|dill|joblib)\b", text, re.M), path
            for call in re.findall(r"np\.load\([^)]*\)", text):
                assert "allow_pickle=False" in call, (path, call)
