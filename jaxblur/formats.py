"""The contract's files as data: the JSON Schemas of capture.json and result.json, the CSV
table's columns, and a validation that names the key at fault.

The schemas ship in the package (``jaxblur/schemas/capture.schema.json`` and
``result.schema.json``, JSON Schema draft 2020-12); docs/formats.md describes the same
fields for a reader. In them a "number" is a finite one (JSON has no NaN, but Python's
json module reads one) and an "integer" is written without a fraction (16, not 16.0). Each
property's ``description`` starts with what it must be ("a number > 0 (...)"): a problem
is reported as ``key `saturation` must be a number > 0 (...), got 'high'``.

This module imports neither JAX nor OpenCV: the command line builds its parser from it.
"""

from __future__ import annotations

import functools
import json
import math
import numbers
from collections.abc import Sequence
from importlib import resources
from typing import Any

__all__ = [
    "SCHEMA_VERSION",
    "CSV_COLUMNS",
    "TRAJECTORY_COLUMNS",
    "TRUTH_TRAJECTORY_COLUMNS",
    "CHANNELS",
    "SCHEMAS",
    "schema",
    "problem",
    "value_problem",
]

# The version of result.json's contract (its schema's "schema_version").
SCHEMA_VERSION = "1.0"
# The columns of `jaxblur export`'s table: one row a dot and moment.
CSV_COLUMNS = (
    "id",
    "moment",
    "t",
    "x_mm",
    "y_mm",
    "z_mm",
    "sd_x_mm",
    "sd_y_mm",
    "sd_z_mm",
    "rx_rad",
    "ry_rad",
    "rz_rad",
    "quality",
)
# The columns of a sequence's trajectories.csv: one row a track, frame and moment.
TRAJECTORY_COLUMNS = (
    "id",
    "frame",
    "moment",
    "time_s",
    "x_mm",
    "y_mm",
    "z_mm",
    "sd_x_mm",
    "sd_y_mm",
    "sd_z_mm",
    "vx_mm_s",
    "vy_mm_s",
    "vz_mm_s",
    "sd_vx_mm_s",
    "sd_vy_mm_s",
    "sd_vz_mm_s",
    "quality",
    "direction",
)
# A synthetic sequence's truth_trajectories.csv: the same rows without the fit's own
# columns (uncertainties, quality, direction).
TRUTH_TRAJECTORY_COLUMNS = tuple(
    c for c in TRAJECTORY_COLUMNS if not c.startswith("sd_") and c not in ("quality", "direction")
)
# capture.json's "channel": how a colour image is read.
CHANNELS = ("gray", "red", "green", "blue")
SCHEMAS = ("capture", "result")


@functools.cache
def _schema_text(name: str) -> str:
    if name not in SCHEMAS:
        raise ValueError(f"schema {name!r} must be one of {', '.join(SCHEMAS)}")
    return resources.files(__package__).joinpath("schemas", f"{name}.schema.json").read_text()


def schema(name: str) -> dict:
    """The JSON Schema of "capture" (capture.json) or "result" (result.json), as a dict
    (a fresh copy: changing it changes nothing here)."""
    return json.loads(_schema_text(name))


def _is_number(checker, x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(x)


def _is_integer(checker, x) -> bool:
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


@functools.cache
def _validator_class():
    from jsonschema import Draft202012Validator, validators

    checker = Draft202012Validator.TYPE_CHECKER.redefine_many(
        {"number": _is_number, "integer": _is_integer}
    )
    return validators.extend(Draft202012Validator, type_checker=checker)


@functools.cache
def _validator(name: str, key: str | None = None):
    root = schema(name)
    if key is not None:
        # One property's schema, with the definitions its references point to.
        root = {"$defs": root.get("$defs", {}), **root["properties"][key]}
    return _validator_class()(root)


def _found(x: Any, limit: int = 80) -> str:
    s = repr(x)
    return s if len(s) <= limit else s[: limit - 1] + "…"


def _key(path: Sequence[str | int]) -> str:
    """A key path as docs/formats.md writes it: ``targets[0].left_px``."""
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


def _resolved(sub: dict, defs: dict) -> dict:
    while isinstance(sub, dict) and "$ref" in sub and "description" not in sub:
        sub = defs.get(sub["$ref"].rsplit("/", 1)[-1], {})
    return sub


_JSON_TYPES = {dict: "an object", list: "a list", str: "a string", bool: "a boolean"}


def _describe(error, defs: dict, document: bool) -> str:
    """One sentence from a jsonschema error: the key, what it must be, what was found."""
    # The expectation is the description of the nearest schema that has one (a branch of
    # an anyOf has none of its own: its parent says what any branch accepts).
    while "description" not in error.schema and error.parent is not None:
        error = error.parent
    key = _key(error.absolute_path)
    if error.validator == "required":
        missing = next(k for k in error.validator_value if k not in error.instance)
        want = _resolved(error.schema.get("properties", {}).get(missing, {}), defs)
        desc = want.get("description")
        return f"missing key `{_join(key, missing)}`" + (f": it must be {desc}" if desc else "")
    if error.validator == "additionalProperties" and isinstance(error.instance, dict):
        known = list(error.schema.get("properties", {}))
        extra = next(k for k in error.instance if k not in known)
        allowed = ", ".join(f"`{_join(key, k)}`" for k in known)
        return f"key `{_join(key, extra)}` is not one of {allowed}"
    desc = error.schema.get("description")
    if desc is None:
        return f"key `{key}`: {error.message}" if key else error.message
    if not key and document:
        what = _JSON_TYPES.get(type(error.instance), type(error.instance).__name__)
        return f"must be {desc}, got {what}"
    if not key:
        return f"must be {desc}, got {_found(error.instance)}"
    return f"key `{key}` must be {desc}, got {_found(error.instance)}"


def problem(data: Any, name: str) -> str | None:
    """What is wrong with `data` (parsed JSON) against the schema `name` ("capture" or
    "result"), as one sentence naming the key (``key `targets[0].left_px` must be [u, v]
    (two finite numbers, px), got [1]``); None if nothing is."""
    from jsonschema.exceptions import best_match

    error = best_match(_validator(name).iter_errors(data))
    return None if error is None else _describe(error, schema(name).get("$defs", {}), True)


def value_problem(value: Any, name: str, key: str) -> str | None:
    """What is wrong with `value` as the top-level `key` of schema `name`, as a phrase to
    follow its source ("must be a number > 0 (...), got 'high'"); None if nothing is."""
    from jsonschema.exceptions import best_match

    error = best_match(_validator(name, key).iter_errors(value))
    return None if error is None else _describe(error, schema(name).get("$defs", {}), False)
