"""The model cache: trained and calibrated models stored under a key of everything their numbers
depend on, and the fingerprints of the code in those keys.

A key holds the code's behaviour, not its text (``kcpmpc.core.atomic.code_digest``: every module's
syntax tree without docstrings and comments), so editing prose keeps every cached model valid
while a changed number in a system's step, a controller or the calibration invalidates them. The
cache lives in ``cache_dir()`` (``kcpmpc.core.atomic.cache_root``, shared with the MPC's compiled
functions); ``cached_model`` reads and writes its entries atomically, one process at a time per
entry. ``kcpmpc.pipeline.calibration.default_model`` and ``kcpmpc.integrations.irsim_run.world_model`` are its users.
"""
from __future__ import annotations

import contextlib
import hashlib
import inspect
import json
import os
import warnings
from pathlib import Path
from typing import Any, Callable, Optional, Tuple

from ..core import (OutputError, one_line, cache_root, check_writable, clean_stale, code_digest, exclusive,
                    package_digest)
from ..models import load_model, save_model
from ..world import System

__all__ = ["cache_dir", "code_fingerprint", "system_fingerprint", "model_key", "cached_model"]

_NOT_IN_THE_NUMBERS = ("__init__.py", "__main__.py", "cli.py", "plotting.py")
_PACKAGE = Path(__file__).resolve().parents[1]


def code_fingerprint() -> str:
    """Hash of the behaviour (``package_digest``) of every kcpmpc module but the command line and
    the figures (so a module added later is covered too): a changed controller, model, scenario
    generator or calibration never reuses a model calibrated by an older one; an edited docstring
    or comment keeps the cache."""
    return package_digest(exclude=_NOT_IN_THE_NUMBERS)


def system_fingerprint(system: System) -> Optional[str]:
    """Hash of the code of a system's dynamics: its class (``System.dynamics_fingerprint``) and,
    for a system defined outside kcpmpc, the behaviour of the whole file that defines it
    (helpers beside the class); None when the source is not visible."""
    fingerprint = system.dynamics_fingerprint()
    if fingerprint is None:
        return None
    h = hashlib.sha256(fingerprint.encode())
    try:
        source = Path(inspect.getsourcefile(type(system)) or "")
        if source.is_file() and _PACKAGE not in source.resolve().parents:
            h.update(code_digest(source.read_text(encoding="utf-8")).encode())
    except (OSError, TypeError, SyntaxError, UnicodeDecodeError):
        return None
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    """Where the models are cached: ``kcpmpc.core.atomic.cache_root()``."""
    return cache_root()


def model_key(task: dict, lift: str, dim: int, seed: int, n_episodes: int, steps: int,
              **more: Any) -> dict:
    """The cache key of a trained and calibrated model (JSON): the ``task`` its calibration ran
    for (with the code's fingerprint), the lift, its dimension, the seed, the training data's
    size, and ``more`` (the lift's options, the system's code...)."""
    return {"task": task, "lift": lift, "dim": dim, "seed": seed, "n_episodes": n_episodes,
            "steps": steps, **more}


def _canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, default=str)


def _digest(value: Any) -> str:
    """SHA-256 of a JSON value's canonical text (sorted keys): a cache entry's name."""
    return hashlib.sha256(_canonical(value).encode()).hexdigest()


_WARNED: set = set()


def _warn_once(message: str) -> None:
    if message not in _WARNED:
        _WARNED.add(message)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


def _usable_cache(directory: Path) -> bool:
    """Whether new models can be written to the cache: created if missing, written to (a probe
    file), its stale temporary files removed. An unwritable cache is warned about once and
    bypassed (entries already in it are still read)."""
    try:
        check_writable(directory, directory=True)
    except OutputError as exc:
        _warn_once(f"model cache bypassed: {exc}")
        return False
    clean_stale(directory)
    return True


def cached_model(name: str, key: dict, build: Callable[[], Tuple[Any, Any, dict]],
                 read: Callable[[dict], Any], cache: bool = True,
                 update: Optional[Callable[[Any, Any], bool]] = None) -> Tuple[Any, Any]:
    """(model, calibration) from the model cache file ``<name>-<hash of key>.kcp``, else
    ``build() -> (model, calibration, extra)``, stored there atomically with the calibration
    (its ``to_dict``; ``read(dict)`` reads it back), the key and ``extra``. A cache that cannot
    be written is warned about once and bypassed; an entry that cannot be read (corrupt,
    hostile, an older format), whose stored key is not ``key`` (another model under its name)
    or whose calibration does not match the file's checksum of ``extra`` (``kcpmpc.models``) or
    its schema is warned about and rebuilt.
    ``update(model, calibration) -> bool`` completes a loaded or built calibration in place (a
    calibration at a deployed margin); when it changed something the entry is rewritten.
    Processes sharing a cache hold the entry's lock (``atomic.exclusive``) from the look-up to
    the write, so a second one waits for the first's model instead of training it again."""
    digest = _digest(key)[:16]
    path = cache_dir() / f"{name}-{digest}.kcp"
    writable = cache and _usable_cache(path.parent)
    # processes sharing the cache build an entry once; the others wait and load it
    with exclusive(path) if writable else contextlib.nullcontext():
        loaded = None
        if cache and os.path.lexists(path):
            try:
                model, extra = load_model(path)
                stored = extra.get("calibration")
                if _canonical(extra.get("key")) != _canonical(key):
                    raise ValueError(f"{path.name}: its stored key is not the key of this model")
                loaded = model, read(stored), extra
            except (ValueError, KeyError, TypeError, AttributeError, OverflowError) as exc:
                _warn_once(f"rebuilding the unreadable cached model: {one_line(str(exc))}")
        changed = loaded is None
        model, calibration, extra = loaded or build()
        if update is not None:
            changed = update(model, calibration) or changed
        if writable and changed:
            if path.is_symlink():  # an entry is a file of the cache: never written through a link
                path.unlink()
            try:
                record = calibration.to_dict()
                save_model(model, path, extra={**extra, "calibration": record, "key": key})
            except OutputError as exc:
                _warn_once(f"cannot write the model cache: {exc}; the model is not cached")
    return model, calibration
