"""The one writer of the docs' generated sections, shared by every benchmark.

A generated section of a doc lies between two marker lines, ``<!-- NAME:begin -->`` and
``<!-- NAME:end -->``; the prose around them belongs to the doc. `write_section` replaces what lies
between the markers and keeps everything else, markers included, byte for byte. The new doc goes to
a temporary file in the doc's directory, is fsynced and renamed onto the doc (peri_cg.files.cache's
`atomic_text`), so that an interrupted run leaves the previous doc, never a half-written one. A doc
without the markers is an error naming both: a section is placed in its doc by hand, once.

The benchmarks run as scripts (``.venv/bin/python benchmarks/NAME.py``), so this folder is the
first entry of sys.path and they import this module as ``_docs``.
"""
from __future__ import annotations

import os


class MissingMarker(LookupError):
    """The doc lacks a marker of the section to write."""


def markers(name: str) -> tuple[str, str]:
    """The begin and end marker lines of the section `name`."""
    return f"<!-- {name}:begin -->", f"<!-- {name}:end -->"


def write_section(path, name: str, text: str) -> None:
    """Replace what lies between the markers of the section `name` in the markdown file `path` with
    `text` (one line break after the begin marker and before the end marker), atomically."""
    from peri_cg.files.cache import atomic_text  # lazily: the scripts initialize PETSc first

    begin, end = markers(name)
    with open(path, encoding="utf-8") as f:
        doc = f.read()
    start = doc.find(begin)
    stop = doc.find(end, start + len(begin)) if start >= 0 else -1
    if stop < 0:
        missing = begin if start < 0 else f"{end} after {begin}"
        raise MissingMarker(f"{os.fspath(path)}: no marker {missing}; the section {name!r} is written between "
                            f"the lines {begin} and {end}: put them where the section belongs")
    atomic_text(path, doc[:start + len(begin)] + "\n" + text.strip("\n") + "\n" + doc[stop:])
