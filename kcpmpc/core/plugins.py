"""Plugins of installed packages and the registries that hold them.

The entry points declared in a group, each loaded with one clear line on failure
(``importlib.metadata``), and ``Registry``: the one registry of named things that kcpmpc's
systems, obstacle kinds, controllers, QP back-ends and predictors each are an instance of (the
same name check, "already registered" message, built-in restore and entry point loading)."""
from __future__ import annotations

from importlib import metadata
from typing import Any, Callable, Dict, Generic, Iterable, List, Mapping, Optional, TypeVar

__all__ = ["entry_points", "entry_point_names", "load_entry_point", "entry_point_label", "Registry", "callable_factory"]


def entry_points(group: str) -> List[Any]:
    """The entry points installed packages declare in ``group`` (not loaded)."""
    try:
        return list(metadata.entry_points(group=group))
    except TypeError:  # Python 3.9: entry_points() takes no arguments and returns a dict
        return list(metadata.entry_points().get(group, []))


def entry_point_names(groups: Iterable[str]) -> Dict[str, List[str]]:
    """The entry point names (sorted, not loaded) of each of ``groups``, from one scan of the
    installed packages' metadata (``entry_points`` scans them once per call)."""
    wanted = set(groups)
    out: Dict[str, List[str]] = {g: [] for g in wanted}
    found = [ep for dist in metadata.distributions() for ep in dist.entry_points]
    for ep in found:
        if ep.group in wanted:
            out[ep.group].append(ep.name)
    return {g: sorted(set(names)) for g, names in out.items()}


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


T = TypeVar("T")


def _qualified(value: Any) -> str:
    """How an "already registered" message names a registered object."""
    obj = value[0] if isinstance(value, tuple) and value else value
    name = getattr(obj, "__qualname__", None)
    return f"{obj.__module__}.{name}" if name and getattr(obj, "__module__", None) else repr(obj)


def callable_factory(what: str) -> Callable[[str, Any], Any]:
    """A ``Registry`` check: the value is a callable factory (a class or a function)."""
    def check(name: str, factory: Any) -> Any:
        if not callable(factory):
            raise ValueError(f"the {what} {name!r} needs a callable factory, got {factory!r}")
        return factory
    return check


class Registry(Generic[T]):
    """Named things of one kind (systems, obstacle kinds, controllers, QP back-ends, predictors):
    kcpmpc's own (``built_in``), those registered at run time, and those installed packages
    declare in the entry point ``group`` (loaded when their name is first asked for).

    ``what`` names the kind in messages ("system", "QP solver"). ``check(name, value)`` validates a
    value before it is registered and returns what is stored (``ValueError`` otherwise);
    ``adapt(name, loaded)`` turns what an entry point loads into a value (default: itself).
    Names keep their registration order, built-in ones first; ``names()`` adds the entry points'
    names (not loaded)."""

    def __init__(self, what: str, built_in: Mapping[str, T], group: Optional[str] = None,
                 check: Optional[Callable[[str, Any], T]] = None,
                 adapt: Optional[Callable[[str, Any], Any]] = None):
        self.what, self.group = what, group
        self._check = check
        self._adapt = adapt
        self._built_in: Dict[str, T] = dict(built_in)
        self._items: Dict[str, T] = dict(built_in)

    def __contains__(self, name: object) -> bool:
        return name in self._items

    def registered(self) -> List[str]:
        """The names registered in this process (built-in ones first), not the entry points'."""
        return list(self._items)

    def names(self) -> List[str]:
        """The registered names, then those installed packages declare (sorted, not loaded)."""
        names = list(self._items)
        if self.group is not None:
            names += sorted({ep.name for ep in entry_points(self.group)} - set(names))
        return names

    def is_built_in(self, name: str) -> bool:
        """Whether ``name`` is one of kcpmpc's own (which ``unregister`` restores)."""
        return name in self._built_in

    def unknown(self, name: Any) -> ValueError:
        """The error of a name that is not known: "unknown WHAT 'x' (did you mean 'y'?); known: ..."."""
        from .validation import did_you_mean

        names = self.names()
        return ValueError(f"unknown {self.what} {name!r}{did_you_mean(name, names)}; known: "
                          f"{', '.join(names)}")

    def get(self, name: str) -> T:
        """The value registered as ``name``, else the entry point of that name loaded (checked and
        registered), else ``unknown(name)``."""
        if name in self._items:
            return self._items[name]
        for ep in entry_points(self.group) if self.group is not None else ():
            if ep.name == name:
                loaded = load_entry_point(ep)
                try:
                    value = self._adapt(name, loaded) if self._adapt is not None else loaded
                    return self.register(name, value)
                except ValueError as exc:
                    raise ValueError(f"the {entry_point_label(ep)} is not a usable {self.what}: "
                                     f"{exc}") from None
        raise self.unknown(name)

    def register(self, name: str, value: Any, replace: bool = False) -> T:
        """Make ``value`` known as ``name`` (``check`` first). A name taken by another value needs
        ``replace=True``; the same value again is fine. Returns what is stored."""
        stored = self._check(name, value) if self._check is not None else value
        if not isinstance(name, str) or not name:
            raise ValueError(f"a {self.what} name must be a non-empty string, got {name!r}")
        old = self._items.get(name)
        if old is not None and old is not stored and old != stored and not replace:
            raise ValueError(f"{self.what} {name!r} is already registered ({_qualified(old)}); "
                             f"pass replace=True to replace it")
        self._items[name] = stored
        return stored

    def unregister(self, name: str) -> None:
        """Forget a registered name; a built-in one is restored, not removed; an unknown name is
        ignored."""
        if name in self._built_in:
            self._items[name] = self._built_in[name]
        else:
            self._items.pop(name, None)
