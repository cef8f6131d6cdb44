"""Runs that a study reads back instead of training again (from study JSONs passed to ``--include``), and the
studies' JSON written whole or not at all (:func:`write_json`).

The documentation keeps its studies' JSON under ``docs/studies/data/``; a study run with ``--include`` on one of them
reports the runs it holds and trains only the ones missing, so a table can be extended, or regenerated, without
its CPU-hours. A kept run counts only if it was run with the settings asked for now.
"""

from __future__ import annotations

import gzip
import json
import os
from collections.abc import Callable, Hashable
from typing import Any

#: Reads a record under ``docs/studies/data`` by name (``make_tables.load_record``); the table modules take it.
Load = Callable[[str], dict[str, Any]]
#: Renders a Markdown table from a header and rows (``make_tables.markdown``).
Markdown = Callable[[list[str], list[list[str]]], str]


def included_runs(
    paths: list[str],
    wanted: dict[Hashable, dict[str, Any]],
    key: Callable[[dict[str, Any]], Hashable],
    check: Callable[[dict[str, Any], dict[str, Any], str], None],
) -> dict[Hashable, dict[str, Any]]:
    """
    :param paths: study JSONs, each with its records under ``"runs"``
    :param wanted: the runs asked for, by key, each with the settings its record must have been run with
    :param key: a record's key (for example its variant and seed)
    :param check: raises where a record (first argument) was run with other settings than the second; the third is
        where it was found, for the message
    :return: by key, the records of the ``wanted`` runs that ``paths`` hold (a later file's record wins)
    """
    found: dict[Hashable, dict[str, Any]] = {}
    for path in paths:
        with open(path) as f:
            for record in json.load(f)["runs"]:
                k = key(record)
                if k in wanted:
                    check(record, wanted[k], f"{path} holds it; leave it out of --include")
                    found[k] = record
    return found


def write_json(path: str, data: Any, compress: bool = False, indent: int | None = 2) -> None:
    """
    Write ``data`` to ``path`` as JSON (gzip-compressed if ``compress``) through a temporary file renamed over it,
    so a run killed while writing leaves the previous file whole.
    """
    tmp = path + ".tmp"
    with gzip.open(tmp, "wt") if compress else open(tmp, "w") as f:
        json.dump(data, f, indent=indent)
    os.replace(tmp, path)
