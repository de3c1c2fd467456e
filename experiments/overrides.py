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


def set_config_value(config, key: str, value) -> None:
    """``config.<dotted key> = value``; ValueError for a key the config does not have or a
    value of the wrong type (``--set train.color_max_hue=3.14``)."""
    *parents, leaf = key.split(".")
    node = config
    for i, part in enumerate(parents):
        if part not in node or not hasattr(node[part], "keys"):
            section = ".".join(parents[: i + 1])
            raise ValueError(f"--set {key}: the config has no section {section!r}")
        node = node[part]
    if leaf not in node:
        raise ValueError(f"--set {key}: the config has no key {key!r}")
    try:
        node[leaf] = value
    except TypeError as error:
        raise ValueError(f"--set {key}={value!r}: {error}") from None


def training_config(task: str, preset: str = "cpu", overrides=()):
    """The task's training config (``experiments/configs/ppi.py``, ``TASK,PRESET``), unlocked,
    with ``overrides`` ((dotted key, value), ...) set; ValueError for an unknown key."""
    import ml_collections

    from experiments.configs import ppi as ppi_configs

    config = ml_collections.ConfigDict(ppi_configs.get_config(f"{task},{preset}").to_dict())
    for key, value in overrides:
        set_config_value(config, key, value)
    return config
