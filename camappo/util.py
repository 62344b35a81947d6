"""Small shared helpers: atomic file writes, scenario overrides from the command line."""

from __future__ import annotations

import ast
import os
import tempfile
from typing import Any

from camappo.scenario import Scenario, ScenarioError


def atomic_write_text(path: str, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file in the same folder and a rename, so that
    an interrupted run never leaves a half-written file."""
    atomic_write_bytes(path, text.encode())


def atomic_write_bytes(path: str, data: bytes) -> None:
    """``atomic_write_text`` for bytes."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """``["av_count=(5, 5)", "obs_vehicles=6"]`` -> {"av_count": (5, 5), "obs_vehicles": 6}.

    Values are Python literals; a bare word is taken as a string (``attack_target=first-straight``).
    """
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ScenarioError(f"--set {item!r} is invalid: expected FIELD=VALUE")
        name, raw = item.split("=", 1)
        name, raw = name.strip(), raw.strip()
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            value = raw
        if isinstance(value, list):
            value = tuple(value)
        out[name] = value
    return out


def scenario_overrides(items: list[str] | None, traffic: str | None = None) -> dict[str, Any]:
    """The Scenario fields of ``--traffic NAME`` (if given), then of ``--set`` ``items`` (which
    win: a mode with one field changed)."""
    from camappo.scenario import traffic_overrides

    return {**(traffic_overrides(traffic) if traffic else {}), **parse_overrides(items)}


def scenario_from_overrides(items: list[str] | None, traffic: str | None = None) -> Scenario:
    return Scenario().with_overrides(**scenario_overrides(items, traffic))


def markdown_table(header, rows) -> list[str]:
    """The lines of a markdown table: ``header`` (column titles) and ``rows`` (cells, each
    turned into text). Every table the package prints or writes comes from here."""
    return (["| " + " | ".join(str(h) for h in header) + " |", "|" + "---|" * len(header)]
            + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])
