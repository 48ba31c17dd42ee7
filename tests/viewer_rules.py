"""How the viewers read a channel: a port of Lichtblick's JSON channel parser
(packages/mcap-support/src/parseChannel.ts and parseJsonSchema.ts), so that the tests
open the files the way a viewer does.

Lichtblick raises an error alert for each channel that its parser refuses.  For a
``json`` channel it needs a ``jsonschema`` schema whose root is an object; each property
must be a boolean, string (plain or base64 ``contentEncoding``), number, integer, an
object (parsed the same way: it must list its properties), an array of one of those
(not of arrays), or a ``oneOf`` of numeric ``const`` alternatives (an enum, as Foxglove's
own schemas write them).  Anything else (no ``type``, a ``const`` or bare ``enum``, an
object without ``properties``, arrays of arrays, ``null``) is an error.
"""

from __future__ import annotations

import json

_SCALARS = ("boolean", "string", "number", "integer")


def schema_errors(schema: object, where: str = "") -> list[str]:
    """What Lichtblick's parseJsonSchema would throw on (empty: it parses)."""
    if not isinstance(schema, dict) or schema.get("type") != "object":
        return [f"{where or 'root'}: expected \"type\": \"object\""]
    props = schema.get("properties")
    if not isinstance(props, dict):  # Object.entries(undefined) throws
        return [f"{where or 'root'}: an object schema without properties"]
    bad: list[str] = []
    for name, prop in props.items():
        at = f"{where}.{name}" if where else name
        if not isinstance(prop, dict):
            bad.append(f"{at}: not a schema")
            continue
        one_of = prop.get("oneOf")
        if isinstance(one_of, list):
            if not all(isinstance(a, dict) and isinstance(a.get("const"), int | float)
                       and not isinstance(a.get("const"), bool) for a in one_of):
                bad.append(f"{at}: oneOf alternatives must have number values")
            continue
        t = prop.get("type")
        if t == "string":
            if prop.get("contentEncoding") not in (None, "base64"):
                bad.append(f"{at}: unsupported contentEncoding")
        elif t in ("boolean", "number", "integer"):
            pass
        elif t == "object":
            bad += schema_errors(prop, at)
        elif t == "array":
            items = prop.get("items")
            it = items.get("type") if isinstance(items, dict) else None
            if it == "object":
                bad += schema_errors(items, at + "[]")
            elif it == "string":
                if items.get("contentEncoding") is not None:
                    bad.append(f"{at}[]: contentEncoding in an array item")
            elif it not in _SCALARS:
                bad.append(f"{at}: array items of type {it!r}")
        else:
            bad.append(f"{at}: type {t!r}")
    return bad


def channel_errors(message_encoding: str, schema_name: str | None,
                   schema_encoding: str | None, schema_data: bytes | None) -> list[str]:
    """What Lichtblick's parseChannel would throw on for a channel (empty: it parses).
    Only ``json`` channels are parsed here: this project writes no other kind for the
    viewers (msgpack, the raw log's encoding, is one Lichtblick refuses outright)."""
    if message_encoding != "json":
        return [f"unsupported message encoding {message_encoding!r}"]
    if schema_encoding != "jsonschema":
        return [f"json with schema encoding {schema_encoding!r} (expected jsonschema)"]
    if not schema_data:
        return []  # schemaless JSON: parsed, no datatypes
    try:
        schema = json.loads(schema_data)
    except ValueError as exc:
        return [f"schema is not JSON ({exc})"]
    if not isinstance(schema, dict):
        return ["schema is not a JSON object"]
    return schema_errors(schema)


def field_types(schema: dict, prefix: str = "") -> dict[str, str]:
    """Every message path the schema gives a plot panel (``.a.b`` -> its JSON type;
    array items as ``[]``), as a viewer's datatypes would list them."""
    out: dict[str, str] = {}
    for name, prop in schema.get("properties", {}).items():
        path = f"{prefix}.{name}"
        if "oneOf" in prop:
            out[path] = "integer"
            continue
        t = prop.get("type")
        if t == "object":
            out.update(field_types(prop, path))
        elif t == "array":
            items = prop.get("items", {})
            if items.get("type") == "object":
                out.update(field_types(items, path + "[]"))
            else:
                out[path + "[]"] = items.get("type", "")
        else:
            out[path] = t
    return out


def mcap_channel_errors(path) -> dict[str, list[str]]:
    """Each channel of an MCAP file that a viewer would refuse, with its reasons."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None, f"{path}: no summary"
    out: dict[str, list[str]] = {}
    for ch in summary.channels.values():
        s = summary.schemas.get(ch.schema_id)
        errs = channel_errors(ch.message_encoding, s.name if s else None,
                              s.encoding if s else None, s.data if s else None)
        if errs:
            out[ch.topic] = errs
    return out


# --- the official schemas ---------------------------------------------------------------

SCHEMAS_PACKAGE = __import__("pathlib").Path(__file__).resolve().parent / "foxglove-schemas"


def official_foxglove_schemas() -> dict[str, dict]:
    """Foxglove's JSON Schemas of its well-known messages, by name (``foxglove.Log``...),
    from the ``@foxglove/schemas`` npm package pinned in tests/foxglove-schemas (a test
    dependency, installed by ``.ci/run`` or here, with npm, the first time)."""
    import shutil
    import subprocess

    module = SCHEMAS_PACKAGE / "node_modules" / "@foxglove" / "schemas" / "jsonschema.js"
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        raise RuntimeError("the official Foxglove schemas need Node.js and npm "
                           "(tests/foxglove-schemas)")
    if not module.exists():
        subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--silent"], cwd=SCHEMAS_PACKAGE,
                       check=True, timeout=600)
    out = subprocess.run(
        [node, "-e", "const s = require(process.argv[1]); const o = {};"
         "for (const [k, v] of Object.entries(s)) o['foxglove.' + k] = v;"
         "process.stdout.write(JSON.stringify(o));", str(module)],
        check=True, capture_output=True, timeout=60)
    return json.loads(out.stdout)
