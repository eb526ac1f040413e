"""JSON schemas of the files gtauav reads back (dataset.json, checkpoint configs), checked with jsonschema.

Only what the code relies on is constrained (types, required keys, ranges):
a hand-edited or damaged file then fails with one line naming the file, the
key and what is wrong, instead of a traceback deep in a reader.
"""

from __future__ import annotations

import json

import jsonschema
import pyarrow as pa

from ..errors import DatasetError, GtauavError
from .format import column_kinds

NUMBER = {"type": "number"}
TEXT = {"type": "string"}
TEXT_OR_NULL = {"type": ["string", "null"]}
GRID = {
    "type": "object",
    "required": ["origin_x", "origin_y", "width_m", "height_m", "tile_size"],
    "properties": {"origin_x": NUMBER, "origin_y": NUMBER, "width_m": {"type": "number", "exclusiveMinimum": 0},
                   "height_m": {"type": "number", "exclusiveMinimum": 0},
                   "tile_size": {"type": "integer", "minimum": 1}},
}
MANIFEST = {
    "type": "object",
    "properties": {
        "tiles": {
            "type": "object",
            "properties": {
                "status": TEXT, "version": TEXT_OR_NULL, "kind": TEXT, "crs_wkt": TEXT_OR_NULL, "grid": GRID,
                "arguments": {"type": "object"}, "tile_count": {"type": "integer", "minimum": 0},
                "tiles_per_zoom": {"type": "object", "additionalProperties": {"type": "integer", "minimum": 0}},
                "maps": {"type": "object", "additionalProperties": {
                    "type": "object", "required": ["grid"],
                    "properties": {"dir": TEXT, "crs_wkt": TEXT_OR_NULL, "grid": GRID}}},
            },
            # finished tiles of one map have their grid (a multi-map dataset has one per map)
            "if": {"required": ["status"], "properties": {"status": {"const": "complete"},
                                                          "kind": {"not": {"const": "multi-map"}}}},
            "then": {"required": ["grid"]},
        },
        "pairing": {
            "type": "object",
            "properties": {"status": TEXT, "tiles_version": TEXT_OR_NULL, "stale_reason": TEXT, "stale_fix": TEXT,
                           "arguments": {"type": "object"}, "thresholds": {"type": "object"},
                           "split": {"type": "object"}, "counts": {"type": "object"}},
        },
        "import": {"type": "object"},
        "crs_wkt": TEXT_OR_NULL,
    },
}


def check_columns(table, path, fix: str) -> None:
    """Refuse a table whose known columns (tables/format.py) hold the wrong kind of value.

    Args:
        table: the pyarrow Table read.
        path: its file, for the error.
        fix: what to do, appended to the error.

    Raises:
        DatasetError: naming the first column that holds text where numbers belong, or the reverse.
    """
    kinds = column_kinds()
    for name, field in zip(table.column_names, table.schema):
        t = field.type
        if kinds.get(name) == "number" and not (pa.types.is_floating(t) or pa.types.is_integer(t) or pa.types.is_null(t)):
            raise DatasetError(f"{path}: column {name} holds {t} values, but must hold numbers; {fix}")
        if kinds.get(name) == "text" and not (pa.types.is_string(t) or pa.types.is_large_string(t) or pa.types.is_null(t)
                                    or pa.types.is_dictionary(t)):
            raise DatasetError(f"{path}: column {name} holds {t} values, but must hold text; {fix}")


def check(document, schema: dict, where: str, fix: str, error: type[GtauavError] = DatasetError) -> None:
    """Check a JSON document against a schema, in one line when it breaks it.

    Args:
        document: the parsed JSON.
        schema: a JSON schema (draft 2020-12).
        where: the file, for the error.
        fix: what to do, appended to the error.
        error: the GtauavError class to raise.

    Raises:
        error: naming ``where``, the key path, the value and what was expected.
    """
    err = jsonschema.exceptions.best_match(jsonschema.Draft202012Validator(schema).iter_errors(document))
    if err is None:
        return
    key = ".".join(str(p) for p in err.absolute_path)
    if err.validator == "required":
        missing = err.message.split("'")[1] if "'" in err.message else err.message
        raise error(f"{where}: {key + '.' if key else ''}{missing} is missing; {fix}")
    key = key or "the top level"
    value = json.dumps(err.instance, default=str)
    value = value if len(value) <= 60 else value[:57] + "..."
    raise error(f"{where}: {key} is {value}, but {_expected(err)}; {fix}")


def _expected(err) -> str:
    if err.validator == "type":
        kinds = err.validator_value if isinstance(err.validator_value, list) else [err.validator_value]
        return "must be " + " or ".join({"object": "a JSON object", "array": "a list", "integer": "a whole number",
                                          "number": "a number", "string": "text", "null": "null"}.get(k, k)
                                         for k in kinds)
    if err.validator in ("minimum", "exclusiveMinimum"):
        return f"must be {'at least' if err.validator == 'minimum' else 'above'} {err.validator_value}"
    if err.validator in ("maximum", "exclusiveMaximum"):
        return f"must be {'at most' if err.validator == 'maximum' else 'below'} {err.validator_value}"
    if err.validator == "enum":
        return "must be one of " + ", ".join(json.dumps(v) for v in err.validator_value)
    return err.message
