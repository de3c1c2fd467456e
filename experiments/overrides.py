"""``KEY=VALUE`` command-line overrides, shared by the experiment tools."""

from __future__ import annotations

import argparse
import json


def parse_override(text: str) -> tuple[str, object]:
    """``"max_contact_points=48"`` -> ("max_contact_points", 48).

    The value is parsed as JSON where it parses (numbers, booleans, lists), else kept as a
    string; the tool that applies the override checks the key.
    """
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE; got {text!r}")
    return key, parse_value(value)


def parse_value(text: str) -> object:
    """The JSON value ``text`` spells (``"48"`` -> 48, ``"true"`` -> True), else ``text``."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text
