"""A scene dict as TOML text (the reverse of the scene reader, for scenes written by programs:
tests, reduced copies of shipped scenes).

    dumps({"body": {"kind": "grid", "extent": [1.0, 0.5]}, "boundary": [{"name": "left"}]})

Top-level tables and arrays of tables; nested tables are written inline. Values: booleans,
numbers, strings, lists and tables.
"""
from __future__ import annotations

import json


def value(v) -> str:
    """One TOML value."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"no TOML value for {type(v).__name__}: {v!r}")


def dumps(data: dict) -> str:
    """TOML text of a scene: each entry a table, or an array of tables when it is a list."""
    lines = []
    for section, content in data.items():
        entries = content if isinstance(content, list) else [content]
        header = f"[[{section}]]" if isinstance(content, list) else f"[{section}]"
        for entry in entries:
            lines.append(header)
            lines += [f"{k} = {value(v)}" for k, v in entry.items()]
            lines.append("")
    return "\n".join(lines)
