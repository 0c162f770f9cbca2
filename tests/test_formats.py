"""The JSON Schemas of capture.json and result.json (jaxblur/schemas, `jaxblur.formats`):
valid schemas, errors that name the key, and docs/formats.md describing the same fields
with the same types. No JAX: these run in a second.

Every result.json the suite writes is checked against its schema by tests/conftest.py.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from jsonschema import Draft202012Validator

from jaxblur import formats
from jaxblur.io import CaptureError, load_capture

DOCS = Path(__file__).resolve().parent.parent / "docs" / "formats.md"
CAPTURE = {"target": {"kind": "dot", "radius_mm": 5.0, "polarity": "bright"}}


def _walk(node, where="#"):
    """Every subschema of a schema, with its JSON pointer."""
    if isinstance(node, dict):
        yield where, node
        for k, v in node.items():
            yield from _walk(v, f"{where}/{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _walk(v, f"{where}/{i}")


@pytest.mark.parametrize("name", formats.SCHEMAS)
def test_schemas_are_valid_and_say_what_they_expect(name):
    """Each schema is a valid draft 2020-12 schema, and every subschema that constrains a
    value describes it (the description is what an error says the value must be)."""
    schema = formats.schema(name)
    Draft202012Validator.check_schema(schema)
    for where, node in _walk(schema):
        if where.endswith("/properties") or "/enum" in where or "/required" in where:
            continue
        if "/anyOf/" in where:  # a branch: its anyOf's description says what any accepts
            continue
        if any(k in node for k in ("type", "const", "enum", "anyOf")):
            assert "description" in node, f"{name}: {where} has no description"


def test_result_schema_version_is_the_contracts():
    assert formats.schema("result")["properties"]["schema_version"]["const"] == (
        formats.SCHEMA_VERSION
    )


@pytest.mark.parametrize(
    "content, message",
    [
        (
            {**CAPTURE, "saturation": "high"},
            "capture.json: key `saturation` must be a number > 0 (a level in the file's units "
            "at and above which pixels are masked), got 'high'",
        ),
        (
            {**CAPTURE, "targets": [{"left_px": [1, 2]}]},
            "capture.json: missing key `targets[0].right_px`: it must be [u, v] (two finite "
            "numbers, px)",
        ),
        (
            {**CAPTURE, "targets": [{"left_px": [1, "a"], "right_px": [3, 4]}]},
            "capture.json: key `targets[0].left_px[1]` must be a finite number (px), got 'a'",
        ),
        (
            {**CAPTURE, "moments": 16.0},
            "capture.json: key `moments` must be a positive integer (N, the moments over the "
            "exposure; 16 if absent), got 16.0",
        ),
        (
            {"target": {"kind": "dot", "radius_mm": float("nan"), "polarity": "bright"}},
            "capture.json: key `target.radius_mm` must be a number > 0 (the dot's radius, mm), "
            "got nan",
        ),
        (
            {"target": {"kind": "dot", "radius_mm": 5}},
            'capture.json: missing key `target.polarity`: it must be "bright" or "dark" (the '
            "dot against its background)",
        ),
        (
            {**CAPTURE, "images": {"left": "a.png", "Right": "b.png"}},
            "capture.json: key `images.Right` is not one of `images.left`, `images.right`",
        ),
        (
            {**CAPTURE, "calibration": ["intrinsics.yml", 3]},
            "capture.json: key `calibration[1]` must be a file name (a non-empty string, "
            "relative to the folder), got 3",
        ),
        ([CAPTURE], "capture.json: must be a JSON object (docs/formats.md"),
    ],
)
def test_a_bad_capture_json_names_the_key(tmp_path, content, message):
    """What `load_capture` raises for a capture.json that breaks its schema: the file, the
    key's path, what it must be, what was found. capture.json is read first, so no other
    file is needed to see it (tests/test_io.py and test_cli.py show the same with them)."""
    (tmp_path / "capture.json").write_text(json.dumps(content))
    with pytest.raises(CaptureError) as e:
        load_capture(tmp_path)
    assert str(e.value).startswith(f"{tmp_path}{Path('/')}{message}"), str(e.value)


def test_nulls_are_absent_keys(tmp_path):
    """An optional key given as null is as if absent: the loader goes on to the default
    calibration file."""
    nulls = {"images": None, "calibration": None, "channel": None, "saturation": None}
    (tmp_path / "capture.json").write_text(json.dumps({**CAPTURE, **nulls, "targets": None}))
    with pytest.raises(CaptureError, match="calibration.yaml: calibration file not found"):
        load_capture(tmp_path)


def _result() -> dict:
    moment = {
        "t": 0.25,
        "D_mm": [1.0, 2.0, 1000.0],
        "r_rad": [0.1, 0.2, 0.0],
        "D_sd_mm": [0.01, 0.01, 0.05],
        "D_cov_mm2": [[1e-4, 0, 0], [0, 1e-4, 0], [0, 0, 2.5e-3]],
    }
    initial = {k: moment[k] for k in ("t", "D_mm", "r_rad")}
    target = {
        "id": "A3",
        "left_px": [812.4, 530.0],
        "right_px": [640.9, 528.7],
        "quality": "suspect",
        "warnings": [{"code": "misfit", "message": "residual RMS is 1.3× the noise"}],
        "converged": True,
        "path_model": "poly4",
        "steps": 41,
        "residual_rms": 2.6,
        "noise_sigma": 2.0,
        "noise_gain": None,
        "psf_var_px2": [0.0, -0.01],
        "crlb_mm": None,
        "seconds": 0.45,
        "flags": ["saturated"],
        "crops_px": [[780, 500, 64, 64], [610, 497, 64, 64]],
        "moments": [moment, {**moment, "t": 0.75}],
        "initial_moments": [initial, {**initial, "t": 0.75}],
    }
    return {
        "schema_version": formats.SCHEMA_VERSION,
        "jaxblur_version": "0.1.0",
        "capture": "CAPTURE",
        "calibration_sha256": "0" * 64,
        "complete": True,
        "conventions": json.loads(json.dumps(_conventions())),
        "settings": {"fit": {}, "search": {}, "gain": "auto"},
        "moments": 2,
        "targets": [target],
        "skipped": [
            {"id": 1, "reason": "touches_border", "left_px": [3.0, 4.0]},
            {"reason": "dot at (1.0, 2.0) in left.png has no match", "hint": None},
        ],
    }


def _conventions() -> dict:
    return {
        "units": {
            "length": "mm",
            "angle": "rad",
            "image": "px",
            "time": "fraction of the exposure",
        },
        **{k: "…" for k in ("world_frame", "stereo", "pixels", "pose", "rotation", "moments")},
        "direction": "…",
    }


def test_a_result_passes_and_a_broken_one_names_the_key():
    good = _result()
    assert formats.problem(good, "result") is None
    bad = json.loads(json.dumps(good))
    bad["targets"][0]["moments"][1]["D_cov_mm2"] = [[1, 0, 0], [0, 1, 0]]
    assert formats.problem(bad, "result") == (
        "key `targets[0].moments[1].D_cov_mm2` must be a 3×3 matrix (a list of three rows "
        "of three numbers, null where not finite), got [[1, 0, 0], [0, 1, 0]]"
    )
    bad = json.loads(json.dumps(good))
    del bad["targets"][0]["initial_moments"][0]["r_rad"]
    assert formats.problem(bad, "result").startswith(
        "missing key `targets[0].initial_moments[0].r_rad`"
    )
    bad = json.loads(json.dumps(good))
    bad["targets"][0]["D_mm"] = [0, 0, 0]  # a key the contract does not have
    assert formats.problem(bad, "result").startswith("key `targets[0].D_mm` is not one of")


# ---------------------------------------------------------------------------- the docs
def _sections() -> dict[str, list[list[str]]]:
    """docs/formats.md's table rows (cells) under each heading."""
    out: dict[str, list[list[str]]] = {}
    head = ""
    for line in DOCS.read_text().splitlines():
        if line.startswith("#"):
            head = line.lstrip("#").strip()
        elif line.startswith("| `"):
            out.setdefault(head, []).append([c.strip() for c in line.strip("|").split("|")])
    return out


_WORDS = {
    "object": "object",
    "boolean": "boolean",
    "string": "string",
    "integer": "integer",
    "number": "number",
    "null": "null",
    "list": "array",
}


def _doc_types(cell: str) -> set[str]:
    """The JSON types a docs/formats.md type cell names ("[u, v]", "3×3": a list; "list of
    strings": a list, whatever its items)."""
    cell = re.sub(r"list of \w+", "list", cell)
    types = {t for w, t in _WORDS.items() if re.search(rf"\b{w}", cell)}
    if cell.startswith("[") or "×" in cell:
        types.add("array")
    return _normal(types)


def _normal(types: set[str]) -> set[str]:
    return types - {"integer"} if "number" in types else types


_PY = {str: "string", bool: "boolean", int: "integer", float: "number", list: "array"}


def _schema_types(node: dict, defs: dict) -> set[str]:
    if "$ref" in node:
        return _schema_types(defs[node["$ref"].rsplit("/", 1)[-1]], defs)
    if "anyOf" in node:
        return _normal(set().union(*(_schema_types(b, defs) for b in node["anyOf"])))
    if "type" in node:
        t = node["type"]
        return _normal({t} if isinstance(t, str) else set(t))
    values = node["enum"] if "enum" in node else [node["const"]]
    return _normal({"null" if v is None else _PY[type(v)] for v in values})


def _lookup(schema: dict, key: str) -> tuple[dict, dict, str]:
    """(the subschema of a docs key such as `targets[i].left_px`, its parent object's
    schema, its own name)."""
    defs = schema.get("$defs", {})
    node, parent, name = schema, schema, ""
    for part in key.split("."):
        name = re.sub(r"\[.\]$", "", part)
        parent = node
        node = node["properties"][name]
        while "$ref" in node:
            node = defs[node["$ref"].rsplit("/", 1)[-1]]
        if part.endswith("]"):
            node = node["items"]
            while "$ref" in node:
                node = defs[node["$ref"].rsplit("/", 1)[-1]]
    return node, parent, name


def _object_keys(schema: dict, node: dict, prefix: str = "") -> set[str]:
    """Every key path the docs should list for an object schema (items of lists as [i])."""
    defs = schema.get("$defs", {})
    keys = set()
    for name, sub in node.get("properties", {}).items():
        key = prefix + name
        keys.add(key)
        while "$ref" in sub:
            sub = defs[sub["$ref"].rsplit("/", 1)[-1]]
        items = sub.get("items")
        while isinstance(items, dict) and "$ref" in items:
            items = defs[items["$ref"].rsplit("/", 1)[-1]]
        if isinstance(items, dict) and "properties" in items:
            keys |= _object_keys(schema, items, f"{key}[i].")
        elif "properties" in sub:
            keys |= _object_keys(schema, sub, f"{key}.")
    return keys


def test_docs_describe_capture_json_as_its_schema():
    """docs/formats.md's capture.json table lists the schema's keys, with their types and
    whether they are required."""
    schema = formats.schema("capture")
    rows = _sections()["capture.json"]
    documented = {r[0].strip("`"): r for r in rows}
    assert set(documented) == _object_keys(schema, schema)
    defs = schema["$defs"]
    for key, (_, type_cell, required, _meaning) in documented.items():
        node, parent, name = _lookup(schema, key)
        assert _doc_types(type_cell) == _schema_types(node, defs), key
        assert (required != "no") == (name in parent.get("required", [])), key


@pytest.mark.parametrize(
    "section, definition",
    [
        ("Top level", None),
        ("targets[i]", "target"),
        ("targets[i].moments[k] and initial_moments[k]", "moment"),
    ],
)
def test_docs_describe_result_json_as_its_schema(section, definition):
    """docs/formats.md's result.json tables list the schema's keys with their types."""
    schema = formats.schema("result")
    defs = schema["$defs"]
    node = schema if definition is None else defs[definition]
    documented = {r[0].strip("`"): r[1] for r in _sections()[section]}
    assert set(documented) == set(node["properties"])
    for key, type_cell in documented.items():
        assert _doc_types(type_cell) == _schema_types(node["properties"][key], defs), key
    if definition == "moment":  # the initial path's moments: the same, less the uncertainty
        initial = set(defs["initial_moment"]["properties"])
        uncertain = {"D_sd_mm", "D_cov_mm2", "dD_dt_mm", "dD_dt_sd_mm"}
        assert initial == set(node["properties"]) - uncertain


def test_docs_name_the_skipped_entries_keys():
    """The keys of a skipped entry that the schema knows are those docs/formats.md names."""
    known = set(formats.schema("result")["$defs"]["skipped"]["properties"])
    text = DOCS.read_text().split("### skipped[i]")[1].split("\n## ")[0]
    assert set(re.findall(r"`([a-z_]+)`", text)) & known == known


@pytest.mark.parametrize(
    "columns, after",
    [
        (formats.CSV_COLUMNS, "one row per dot and moment, with a header: `"),
        (
            formats.TRAJECTORY_COLUMNS,
            "`trajectories.csv` | one row per marker, frame and moment: `",
        ),
        (
            formats.TRUTH_TRAJECTORY_COLUMNS,
            "has a header and one row per marker, frame and moment: `",
        ),
    ],
)
def test_docs_list_each_csvs_columns_in_order(columns, after):
    """The columns each CSV writer uses are those docs/formats.md lists, in its order."""
    text = " ".join(DOCS.read_text().split())
    assert after in text, after
    listed = text.split(after, 1)[1].split("`", 1)[0]
    assert tuple(c.strip() for c in listed.split(",")) == columns
