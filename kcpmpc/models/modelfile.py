"""Model files (``.kcp``): data only, validated field by field, rebuilt from arrays and parameters.

A model file is a ZIP archive with exactly these members:

* ``header.json``: ``{"format": "kcpmpc-model", "version": 3, "model": <estimator>,
  "arrays": {name: {"dtype", "shape", "sha256"}}, "extra": <free JSON>, "extra_sha256": <hex>}``;
  ``extra_sha256`` is the SHA-256 of ``extra``'s canonical JSON (``canonical_json``), so the
  calibration stored there is checked like the arrays. Version 2 files (no ``extra_sha256``) are
  still read, with a logged note that their ``extra`` carries no checksum;
* ``arrays/<name>.npy``: one numpy array each, written and read with ``allow_pickle=False``.

An ``<estimator>`` is ``{"estimator": {"class": NAME, "params": {...}, "learned": {...}}}``:
``NAME`` is looked up in a registry of known classes (never an import path from the file),
``params`` are the estimator's ``get_params(deep=False)`` and ``learned`` its fitted attributes
(public names ending in ``_``, scikit-learn's convention). Values are JSON scalars (finite
numbers), lists, and single-key tagged objects: ``{"tuple": [...]}``, ``{"dict": {...}}``,
``{"array": name}`` and nested ``{"estimator": ...}``, so a lift made of a list of feature blocks,
each an estimator, needs no code of its own. Loading rebuilds every object with its class's
constructor and sets its learned attributes; the CasADi functions the MPC uses are always rebuilt
from those arrays (``casadi_functions()``). Nothing is deserialised that could execute: no
pickle, no ``casadi.Function.deserialize``, no imports named by the file.

A new estimator class becomes storable by ``register_model_class(cls)`` at import time of its
module (``kcpmpc.models.lifting`` and ``kcpmpc.models.encoder`` register theirs); modules listed in
``BUILTIN_MODULES`` are imported before a class name is looked up, so a module that registers
classes is added there.

Every check failure is a ``ModelFileError`` (a ``ValueError``): one line naming the file and what
is wrong (not a ZIP, a corrupt member, a missing or extra member, a checksum of an array or of
``extra``, shape or dtype that
does not match the header, a non-finite number, an unknown class, parameter or tag, JSON nested
too deeply or too large, a model that does not evaluate). Limits: header ``MAX_HEADER_BYTES``
and ``MAX_HEADER_DEPTH``; ``extra`` nested at most ``MAX_EXTRA_DEPTH``; at most ``MAX_ARRAYS``
arrays of ``MAX_ARRAY_BYTES`` each and ``MAX_TOTAL_BYTES`` in all (uncompressed).
"""
from __future__ import annotations

import hashlib
import importlib
import inspect
import io
import json
import re
import zipfile
from pathlib import Path
from typing import Any, Dict, NoReturn, Optional

import numpy as np

from ..core import atomic_write, check_is_fitted, check_number, value_depth
from ..core.archive import (MAX_EXTRA_DEPTH, MAX_HEADER_BYTES, MODEL_DTYPES, MODEL_FORMAT, MODEL_VERSION, ModelArchive,
                            ModelFileError, canonical_json, first_line, read_model_archive)

__all__ = ["ModelFileError", "register_model_class", "model_classes", "save_model", "load_model",
           "save_estimator", "load_estimator", "canonical_json", "FORMAT", "VERSION"]

FORMAT, VERSION = MODEL_FORMAT, MODEL_VERSION
BUILTIN_MODULES = ("kcpmpc.models.lifting", "kcpmpc.models.encoder")
MAX_SIZE = 100_000          # n_x_, n_u_, lift_dim_ of a stored model
_TAGS = ("tuple", "dict", "array", "estimator")
_ATTR = re.compile(r"^[A-Za-z][A-Za-z0-9_]*_$")

_CLASSES: Dict[str, type] = {}


def register_model_class(cls: type, name: Optional[str] = None) -> type:
    """Make an estimator class storable in model files under ``name`` (its class name by
    default). Its constructor parameters must be its ``get_params`` (scikit-learn style); use as
    a decorator or a call at import time. Registering another class under a taken name raises."""
    name = cls.__name__ if name is None else name
    if _CLASSES.get(name, cls) is not cls:
        raise ValueError(f"model class name {name!r} is already registered for {_CLASSES[name]!r}")
    _CLASSES[name] = cls
    return cls


def model_classes() -> Dict[str, type]:
    """The registered classes by name (after importing ``BUILTIN_MODULES``)."""
    for module in BUILTIN_MODULES:
        importlib.import_module(module)
    return dict(_CLASSES)


def _param_names(cls: type) -> list:
    """The constructor's named parameters (what scikit-learn's ``get_params`` returns)."""
    return [name for name, p in inspect.signature(cls).parameters.items()
            if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]


# -- writing ---------------------------------------------------------------------------------------
class _Writer:
    def __init__(self):
        self.arrays: Dict[str, np.ndarray] = {}

    def encode(self, value: Any, where: str) -> Any:
        if value is None or isinstance(value, (bool, str)):
            return value
        if isinstance(value, (np.bool_,)):
            return bool(value)
        if isinstance(value, (int, np.integer)):
            return int(value)
        if isinstance(value, (float, np.floating)):
            if not np.isfinite(value):
                raise ValueError(f"{where}: cannot store the non-finite number {value}")
            return float(value)
        if isinstance(value, np.ndarray):
            if value.dtype.name not in MODEL_DTYPES:
                raise ValueError(f"{where}: cannot store an array of dtype {value.dtype}")
            if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
                raise ValueError(f"{where}: cannot store an array with non-finite entries")
            name = f"a{len(self.arrays)}"
            self.arrays[name] = np.ascontiguousarray(value)
            return {"array": name}
        if isinstance(value, list):
            return [self.encode(v, f"{where}[{i}]") for i, v in enumerate(value)]
        if isinstance(value, tuple):
            return {"tuple": [self.encode(v, f"{where}[{i}]") for i, v in enumerate(value)]}
        if isinstance(value, dict):
            if not all(isinstance(k, str) for k in value):
                raise ValueError(f"{where}: cannot store a dict with keys that are not strings")
            return {"dict": {k: self.encode(v, f"{where}.{k}") for k, v in value.items()}}
        cls_name = next((n for n, c in _CLASSES.items() if c is type(value)), None)
        if cls_name is None:
            raise ValueError(f"{where}: cannot store a {type(value).__name__}; estimator classes "
                             f"are made storable with kcpmpc.models.modelfile.register_model_class")
        params = value.get_params(deep=False)
        learned = {k: v for k, v in vars(value).items() if _ATTR.match(k) and k not in params}
        return {"estimator": {
            "class": cls_name,
            "params": {k: self.encode(v, f"{where}.{k}") for k, v in params.items()},
            "learned": {k: self.encode(v, f"{where}.{k}") for k, v in learned.items()}}}


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def save_model(model, path: str | Path, extra: Optional[dict] = None) -> None:
    """Write a fitted model and ``extra`` (JSON: the calibration, the system, training settings)
    to one file, atomically (``kcpmpc.core.atomic``). Raises ``ValueError`` for an unfitted model or
    a value the format cannot hold (naming it), before anything is written."""
    check_is_fitted(model, "n_x_", name="model")
    save_estimator(model, path, extra)


def save_estimator(model, path: str | Path, extra: Optional[dict] = None) -> None:
    """``save_model`` for any registered estimator (``register_model_class``), fitted or not:
    the same format and checks, without the lifted model's (another layer's fitted estimator,
    such as ``kcpmpc.prediction``'s obstacle regions, validates itself after ``load_estimator``)."""
    extra = {} if extra is None else extra
    if not isinstance(extra, dict):
        raise ValueError(f"extra must be a dict, got {type(extra).__name__}")
    if value_depth(extra, MAX_EXTRA_DEPTH) > MAX_EXTRA_DEPTH:
        raise ValueError(f"extra is nested more than {MAX_EXTRA_DEPTH} levels deep")
    writer = _Writer()
    encoded = writer.encode(model, "model")
    blobs = {name: _npy(a) for name, a in writer.arrays.items()}
    header = {"format": FORMAT, "version": VERSION, "model": encoded,
              "arrays": {name: {"dtype": a.dtype.name, "shape": list(a.shape),
                                "sha256": hashlib.sha256(blobs[name]).hexdigest()}
                         for name, a in writer.arrays.items()},
              "extra": extra}
    try:
        header["extra_sha256"] = hashlib.sha256(canonical_json(extra)).hexdigest()
        text = json.dumps(header, indent=1, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"extra is not plain JSON with finite numbers: {exc}") from None
    if len(text) > MAX_HEADER_BYTES:
        raise ValueError(f"the model's header would be {len(text)} bytes, more than {MAX_HEADER_BYTES}")
    with atomic_write(path, "wb") as f, zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("header.json", text)
        for name, blob in blobs.items():
            zf.writestr(f"arrays/{name}.npy", blob)


# -- reading ---------------------------------------------------------------------------------------
class _Reader:
    def __init__(self, path, arrays: Dict[str, np.ndarray]):
        self.path = path
        self.arrays = arrays
        self.used: set = set()

    def fail(self, message: str) -> NoReturn:
        raise ModelFileError(self.path, message)

    def decode(self, value: Any, where: str) -> Any:
        if value is None or isinstance(value, (bool, str, int)):
            return value
        if isinstance(value, float):
            if not np.isfinite(value):
                self.fail(f"{where}: non-finite number")
            return value
        if isinstance(value, list):
            return [self.decode(v, f"{where}[{i}]") for i, v in enumerate(value)]
        if not isinstance(value, dict) or len(value) != 1 or next(iter(value)) not in _TAGS:
            keys = sorted(value) if isinstance(value, dict) else type(value).__name__
            self.fail(f"{where}: expected a scalar, a list or one of the tagged objects "
                      f"{', '.join(_TAGS)}; got {keys}")
        (tag, body), = value.items()
        if tag == "tuple":
            if not isinstance(body, list):
                self.fail(f"{where}: a tuple must hold a list")
            return tuple(self.decode(v, f"{where}[{i}]") for i, v in enumerate(body))
        if tag == "dict":
            if not isinstance(body, dict):
                self.fail(f"{where}: a dict must hold an object")
            return {k: self.decode(v, f"{where}.{k}") for k, v in body.items()}
        if tag == "array":
            if not isinstance(body, str) or body not in self.arrays:
                self.fail(f"{where}: refers to an array {body!r} that the file does not hold")
            self.used.add(body)
            return self.arrays[body].copy()
        return self.estimator(body, where)

    def estimator(self, body: Any, where: str):
        if not isinstance(body, dict) or set(body) != {"class", "params", "learned"}:
            self.fail(f"{where}: an estimator needs exactly the keys class, params, learned")
        name = body["class"]
        cls = _CLASSES.get(name) if isinstance(name, str) else None
        if cls is None:
            self.fail(f"{where}: unknown model class {name!r}; known: {', '.join(sorted(_CLASSES))}")
        params, learned = body["params"], body["learned"]
        if not isinstance(params, dict) or not isinstance(learned, dict):
            self.fail(f"{where}: params and learned must be objects")
        known = _param_names(cls)
        unknown = sorted(set(params) - set(known))
        if unknown:
            self.fail(f"{where}: unknown parameter {unknown[0]!r} of {name}; known: {', '.join(known)}")
        kwargs = {k: self.decode(v, f"{where}.{k}") for k, v in params.items()}
        try:
            obj = cls(**kwargs)
        except Exception as exc:  # a registered class refusing its stored parameters
            self.fail(f"{where}: {name} refuses its parameters: {first_line(exc)}")
        for k, v in learned.items():
            if not _ATTR.match(k) or k in known or hasattr(cls, k):
                self.fail(f"{where}: {k!r} is not a learned attribute name (letters, digits and "
                          f"_, ending in _, not a parameter or a class attribute)")
            setattr(obj, k, self.decode(v, f"{where}.{k}"))
        return obj


def _check_model(path: Path, model) -> None:
    """The rebuilt object must be a fitted lifted model whose arrays fit together: sizes in
    range, the numpy prediction defined, finite and equal to the CasADi one at a probe point."""
    from ..core import Model

    def fail(message: str) -> NoReturn:
        raise ModelFileError(path, message)

    if not isinstance(model, Model):
        fail(f"the stored {type(model).__name__} is not a fitted lifted model")
    for name in ("n_x_", "n_u_", "lift_dim_"):
        try:
            check_number(name, getattr(model, name), integer=True, at_least=1, at_most=MAX_SIZE)
        except ValueError as exc:
            fail(str(exc))
    try:
        # a probe point off zero, where features such as log or 1/x of a learned lift are singular
        x, u = np.full((1, model.n_x_), 0.1), np.full((1, model.n_u_), 0.1)
        numeric = np.asarray(model.predict(x, u), dtype=float)
        predict: Any = model.casadi_functions()["predict"]
        symbolic = np.asarray(predict(x[0], u[0]), dtype=float).ravel()
        ok = numeric.shape == (1, model.n_x_) and np.all(np.isfinite(numeric)) \
            and np.allclose(numeric[0], symbolic, rtol=1e-6, atol=1e-9)
    except Exception as exc:  # wrong shapes or values inside a registered class
        fail(f"the stored model does not evaluate ({first_line(exc)})")
    if not ok:
        fail("the stored model's prediction is not finite or differs from its CasADi export")


def load_model(path: str | Path, archive: Optional[ModelArchive] = None):
    """Read a file written by ``save_model``: returns (model, extra). The model predicts
    identically; any problem with the file is a one-line ``ModelFileError``. ``archive``: the
    file's ``read_model_archive``, if already read."""
    model, extra = load_estimator(path, archive)
    _check_model(Path(path), model)
    return model, extra


def load_estimator(path: str | Path, archive: Optional[ModelArchive] = None):
    """Read a file written by ``save_estimator`` (or ``save_model``): (estimator, extra), every
    check of ``load_model`` but the lifted model's (the caller checks what it expects). The
    archive is checked by ``kcpmpc.core.archive.read_model_archive`` (its directory, then its
    header, before any array member is decompressed), or given as ``archive``, that function's
    result for this file (the command line reads it before the heavy imports)."""
    path = Path(path)
    archive = read_model_archive(path) if archive is None else archive
    header, arrays = archive.header, archive.arrays
    model_classes()  # the built-in classes registered
    reader = _Reader(path, arrays)
    model = reader.estimator(header["model"].get("estimator") if isinstance(header["model"], dict)
                             and set(header["model"]) == {"estimator"} else None, "model")
    unused = sorted(set(arrays) - reader.used)
    if unused:
        raise ModelFileError(path, f"array {unused[0]} is stored but not used")
    return model, header["extra"]
