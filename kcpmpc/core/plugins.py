"""Plugins of installed packages: the entry points declared in a group, each loaded with one clear
line on failure (``importlib.metadata``). kcpmpc's registries (systems, obstacle kinds,
controllers) list and load their plugins through these two functions."""
from __future__ import annotations

from importlib import metadata
from typing import Any, List

__all__ = ["entry_points", "load_entry_point", "entry_point_label"]


def entry_points(group: str) -> List[Any]:
    """The entry points installed packages declare in ``group`` (not loaded)."""
    try:
        return list(metadata.entry_points(group=group))
    except TypeError:  # Python 3.9: entry_points() takes no arguments and returns a dict
        return list(metadata.entry_points().get(group, []))


def load_entry_point(ep: Any) -> Any:
    """The object entry point ``ep`` names; a plugin that fails to import raises ``ValueError``
    "cannot load the entry point NAME (VALUE) of group GROUP: TYPE: MESSAGE"."""
    try:
        return ep.load()
    except Exception as exc:  # a broken plugin: one line naming it
        raise ValueError(f"cannot load the {entry_point_label(ep)}: {type(exc).__name__}: {exc}") from None


def entry_point_label(ep: Any) -> str:
    """How messages name an entry point: "entry point 'NAME' (VALUE) of group 'GROUP'"."""
    return f"entry point {ep.name!r} ({ep.value}) of group {ep.group!r}"
