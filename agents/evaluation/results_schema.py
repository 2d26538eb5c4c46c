"""The JSON files `rfusion eval` writes (`summary.json`, `report.json`, `table1.json`), as
schemas of what `agents.evaluation.report.render_report` reads, and `read_json`, which refuses
a file that is not shaped so with `ReportError` naming the file and the field.

A schema is a type; a tuple of schemas (any one of them); a list [s] (every element is s); a
dict {key: s} of required keys, where `MayLack(s)` marks a key that an evaluation without that
part leaves out; or {str: s} (a mapping whose every value is s).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from rfusion_jax.files import one_line


class ReportError(ValueError):
    """A results file (`summary.json`, `report.json`, `table1.json`, `episodes.npz`) is
    missing, corrupt or not shaped as `rfusion eval` writes it."""


@dataclass(frozen=True)
class MayLack:
    """A key that may be absent (a part of the evaluation that did not run); where it is
    present, `schema` holds for its value and the keys of `along` are required beside it."""
    schema: object
    along: dict = field(default_factory=dict)


_NUM = (int, float)
_OPT = (int, float, type(None))
_BANKS = [{"path": str, "category": str, "scenes": int, "bank_seed": (int, type(None)),
           "generator_version": int}]
_ORDERED_MODE = {"n": int, "all_success_rate": _NUM,
                 "items": [{k: _NUM for k in ("success_rate", "median_picks", "median_travel_m",
                                              "median_vantage_points")}]}
SUMMARY_SCHEMA = {
    "commit": (str, type(None)), "config_hash": str, "seed": int, "policy": str,
    "rf_model": MayLack(str),
    "bank": [{"category": str, "scenes": int, "generator_version": int}],
    "methods": {str: {
        "n": int, "median_error_m": _OPT, "p90_error_m": _OPT, "median_travel_m": _OPT,
        "p90_travel_m": _OPT, "median_vantage_points": _NUM, "success_rate": _NUM,
        # `agents.evaluation.models.model_summary`
        "moves": MayLack(int, {"rereads": int, "reread_fraction": _OPT, "median_crlb_m": _OPT,
                               "median_crlb_delta_m": _OPT, "efficiency": _OPT,
                               "efficiency_delta": _OPT})}},
    "retrieval_source": MayLack({"commit": (str, type(None)), "policy": str, "seed": int,
                                 "banks": _BANKS}),
    "compare": MayLack({"model": str, "dir": str}),
    "ordered_retrieval": MayLack({"targets": int, "seed": int, "banks": _BANKS,
                                  "categories": {str: {"reuse": _ORDERED_MODE,
                                                       "scratch": _ORDERED_MODE}}}),
}
REPORT_SCHEMA = {
    "rows": [{"quantity": str, "section": str, "ours": _OPT, "paper": _OPT, "ratio": _OPT,
              "n": int, "ci95": ([_OPT], type(None)), "unit": str}],
    # `agents.evaluation.models.bar_by_category` and `bound_by_vantage`
    "bar": MayLack([{"category": str, "n": int, "rfusion_median_error_m": _NUM,
                     "array_median_error_m": _NUM, "travel_ratio": _NUM,
                     "travel_ratio_ci95": [_NUM], "error_gap_m": _NUM,
                     "error_gap_ci95": [_NUM], "met": bool}]),
    "bound_by_vantage": MayLack(({"vantage_points": [int], "median_error_m": [_NUM],
                                  "median_crlb_m": [_OPT], "median_crlb_delta_m": [_OPT]},
                                 type(None))),  # None: no stopping-free rollouts
}
TABLE1_SCHEMA = {"orientations_deg": [_NUM],
                 "methods": {str: {"n": [int], "failed_rate": [_NUM], "median_error_m": [_OPT]}}}


def schema_problem(value, schema, where: str = "") -> str:
    """'' when `value` has the shape of `schema`, else the first dotted field that has not."""
    name = where or "<top>"
    if isinstance(schema, tuple) and not all(isinstance(s, type) for s in schema):
        problems = [schema_problem(value, s, where) for s in schema]
        return "" if "" in problems else problems[0]
    if isinstance(schema, list):
        if not isinstance(value, list):
            return f"field '{name}' must be a list"
        return next((p for i, v in enumerate(value)
                     if (p := schema_problem(v, schema[0], f"{where}[{i}]"))), "")
    if isinstance(schema, dict):
        return _dict_problem(value, schema, where)
    types = schema if isinstance(schema, tuple) else (schema,)
    if isinstance(value, bool) and bool not in types or not isinstance(value, types):
        return f"field '{name}' is {type(value).__name__}, expected " \
               f"{' or '.join(t.__name__ for t in types)}"
    return ""


def _dict_problem(value, schema: dict, where: str) -> str:
    if not isinstance(value, dict):
        return f"field '{where or '<top>'}' must be an object"
    at = lambda k: f"{where}.{k}".lstrip(".")  # noqa: E731
    if set(schema) == {str}:
        return next((p for k, v in value.items() if (p := schema_problem(v, schema[str], at(k)))),
                    "")
    required = {}
    for k, s in schema.items():
        if isinstance(s, MayLack):
            if k not in value:
                continue
            required[k] = s.schema
            required.update(s.along)
        else:
            required[k] = s
    for k, s in required.items():
        if k not in value:
            return f"field '{at(k)}' is missing"
        if p := schema_problem(value[k], s, at(k)):
            return p
    return ""


def read_json(path: str | Path, schema=None):
    """The JSON in `path`, checked against `schema`; `ReportError` naming the file otherwise."""
    path = Path(path)
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise ReportError(f"{path}: no such file (run `rfusion eval` first)") from None
    except OSError as e:
        raise ReportError(f"{path}: cannot read it ({e.strerror or e})") from None
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise ReportError(f"{path}: not JSON ({one_line(e)})") from None
    why = "" if schema is None else schema_problem(data, schema)
    if why:
        raise ReportError(f"{path}: {why}")
    return data
