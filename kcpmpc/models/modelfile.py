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
import logging
import math
import re
import zipfile
from pathlib import Path
from typing import Any, Dict, NoReturn, Optional

import numpy as np

from ..core import (EXPANSION_FLOOR, MAX_EXPANSION, InputFileError, atomic_write, check_file, check_is_fitted,
                    check_number, is_number, loads, value_depth)

__all__ = ["ModelFileError", "register_model_class", "model_classes", "save_model", "load_model",
           "save_estimator", "load_estimator", "canonical_json", "FORMAT", "VERSION"]

FORMAT, VERSION = "kcpmpc-model", 3
READ_VERSIONS = (2, 3)  # version 2: the same, without extra_sha256
BUILTIN_MODULES = ("kcpmpc.models.lifting", "kcpmpc.models.encoder")
MAX_FILE_BYTES = 2**30
MAX_HEADER_BYTES = 16 * 2**20
MAX_HEADER_DEPTH = 64
MAX_EXTRA_DEPTH = 16
MAX_ARRAYS = 4096
MAX_ARRAY_BYTES = 256 * 2**20
MAX_TOTAL_BYTES = 2**30
_NPY_HEADER_BYTES = 65_536  # an .npy member's own header (numpy's limit of its length)
MAX_SIZE = 100_000          # n_x_, n_u_, lift_dim_ of a stored model
_DTYPES = ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
           "float32", "float64")
_TAGS = ("tuple", "dict", "array", "estimator")
_HEADER_KEYS = {"format", "version", "model", "arrays", "extra", "extra_sha256"}
_LOG = logging.getLogger(__name__)
_ATTR = re.compile(r"^[A-Za-z][A-Za-z0-9_]*_$")
_ARRAY_NAME = re.compile(r"^a[0-9]{1,6}$")

_CLASSES: Dict[str, type] = {}


class ModelFileError(ValueError):
    """A model file that is not a valid kcpmpc model: one line naming the file and the problem."""

    def __init__(self, path, message: str):
        self.path = str(path)
        self.message = " ".join(str(message).split())
        super().__init__(f"model file {self.path}: {self.message}")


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
            if value.dtype.name not in _DTYPES:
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


def canonical_json(value: Any) -> bytes:
    """The one byte form of a JSON value that its checksums are taken of: sorted keys, no
    whitespace, finite numbers only (``ValueError`` otherwise)."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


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
            self.fail(f"{where}: {name} refuses its parameters: {_first_line(exc)}")
        for k, v in learned.items():
            if not _ATTR.match(k) or k in known or hasattr(cls, k):
                self.fail(f"{where}: {k!r} is not a learned attribute name (letters, digits and "
                          f"_, ending in _, not a parameter or a class attribute)")
            setattr(obj, k, self.decode(v, f"{where}.{k}"))
        return obj


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


def _open_archive(path: Path, zf: zipfile.ZipFile) -> Dict[str, zipfile.ZipInfo]:
    """The archive's directory, checked before anything is decompressed: no member twice, at most
    ``MAX_ARRAYS + 1`` members, a ``header.json``, sizes within the limits and, in all, within
    ``MAX_TOTAL_BYTES`` and ``MAX_EXPANSION`` times the file's size (plus ``EXPANSION_FLOOR``)."""
    def fail(message: str) -> NoReturn:
        raise ModelFileError(path, message)

    infos = zf.infolist()
    names = [i.filename for i in infos]
    if len(names) != len(set(names)):
        fail("a member is stored twice")
    if len(infos) > MAX_ARRAYS + 1:
        fail(f"{len(infos)} members, more than the limit of {MAX_ARRAYS + 1}")
    if "header.json" not in names:
        if "meta.json" in names:
            fail("written by an older kcpmpc (format 1, which stored executable CasADi "
                 "functions); it is not read any more: train the model again")
        fail("not a kcpmpc model file (no header.json member)")
    limit_total = min(MAX_TOTAL_BYTES, MAX_EXPANSION * path.stat().st_size + EXPANSION_FLOOR)
    total = 0
    for info in infos:
        limit = MAX_HEADER_BYTES if info.filename == "header.json" else MAX_ARRAY_BYTES
        if info.file_size > limit:
            fail(f"member {info.filename} is {info.file_size} bytes, more than the limit of {limit}")
        total += info.file_size
    if total > limit_total:
        fail(f"{total} bytes uncompressed, more than the limit of {limit_total} for a file of "
             f"{path.stat().st_size} bytes")
    return {i.filename: i for i in infos}


def _read_member(path: Path, zf: zipfile.ZipFile, info: zipfile.ZipInfo) -> bytes:
    """One member's bytes (the archive's CRC checked), never more than its directory entry says."""
    try:
        with zf.open(info) as f:
            blob = f.read(info.file_size + 1)
    except Exception as exc:  # zipfile and zlib on hostile bytes raise many exception types
        raise ModelFileError(path, f"corrupt ZIP archive ({_first_line(exc)})") from None
    if len(blob) != info.file_size:
        raise ModelFileError(path, f"member {info.filename} does not have the size its directory entry says")
    return blob


def _check_header(path: Path, header: Any) -> None:
    def fail(message: str) -> NoReturn:
        raise ModelFileError(path, message)

    if not isinstance(header, dict):
        fail(f"header.json must be a JSON object, got {type(header).__name__}")
    if header.get("format") != FORMAT:
        fail(f"not a kcpmpc model file (format {header.get('format')!r})")
    version = header.get("version")
    if type(version) is not int or version not in READ_VERSIONS:
        fail(f"format version {version!r}; this kcpmpc reads versions "
             f"{', '.join(map(str, READ_VERSIONS))}")
    keys = _HEADER_KEYS if version == VERSION else _HEADER_KEYS - {"extra_sha256"}
    if set(header) != keys:
        missing, unknown = sorted(keys - set(header)), sorted(set(header) - keys)
        fail(f"header.json: missing key {missing[0]!r}" if missing else
             f"header.json: unknown key {unknown[0]!r}")
    if not isinstance(header["extra"], dict):
        fail(f"header.json: extra must be an object, got {type(header['extra']).__name__}")
    if value_depth(header["extra"], MAX_EXTRA_DEPTH) > MAX_EXTRA_DEPTH:
        fail(f"header.json: extra is nested more than {MAX_EXTRA_DEPTH} levels deep")
    if version != VERSION:
        _LOG.info("model file %s: format version %s, whose extra (the calibration) carries no checksum; "
                  "saving it again adds one", path, version)
    elif hashlib.sha256(canonical_json(header["extra"])).hexdigest() != header["extra_sha256"]:
        fail("extra (the calibration and settings) does not match its SHA-256 checksum "
             "(the file was edited or is corrupt)")
    if not isinstance(header["arrays"], dict):
        fail("header.json: arrays must be an object")


def _check_specs(path: Path, specs: dict, infos: Dict[str, zipfile.ZipInfo]) -> Dict[str, str]:
    """The header's array declarations against the archive's directory, before any array is
    read: every member declared (an unexpected one is refused unread), every declared array
    present, and each member's size that of its declared dtype and shape (plus the ``.npy``
    header). Returns {member: array name}."""
    def fail(message: str) -> NoReturn:
        raise ModelFileError(path, message)

    expected = {f"arrays/{name}.npy": name for name in specs}
    unexpected = sorted(set(infos) - set(expected) - {"header.json"})
    if unexpected:
        fail(f"unexpected member {unexpected[0]}")
    for member, name in expected.items():
        spec = specs[name]
        if not _ARRAY_NAME.match(name):
            fail(f"header.json: bad array name {name!r}")
        if member not in infos:
            fail(f"missing member {member}")
        if (not isinstance(spec, dict) or set(spec) != {"dtype", "shape", "sha256"}
                or spec["dtype"] not in _DTYPES or not isinstance(spec["shape"], list)
                or len(spec["shape"]) > 32
                or not all(is_number(n) and isinstance(n, int) and 0 <= n <= MAX_ARRAY_BYTES
                           for n in spec["shape"])
                or not isinstance(spec["sha256"], str)):
            fail(f"header.json: arrays.{name} must be {{dtype (one of {', '.join(_DTYPES)}), "
                 f"shape (a list of at most 32 sizes), sha256}}")
        data = math.prod(spec["shape"]) * np.dtype(spec["dtype"]).itemsize
        if not data <= infos[member].file_size <= data + _NPY_HEADER_BYTES:
            fail(f"member {member} is {infos[member].file_size} bytes, not the size of the "
                 f"{spec['dtype']} {spec['shape']} array the header declares")
    return expected


def _load_arrays(path: Path, zf: zipfile.ZipFile, expected: Dict[str, str], specs: dict,
                 infos: Dict[str, zipfile.ZipInfo]) -> Dict[str, np.ndarray]:
    def fail(message: str) -> NoReturn:
        raise ModelFileError(path, message)

    arrays = {}
    for member, name in expected.items():
        spec = specs[name]
        blob = _read_member(path, zf, infos[member])
        if hashlib.sha256(blob).hexdigest() != spec["sha256"]:
            fail(f"member {member} does not match its SHA-256 checksum (the file is corrupt)")
        try:
            a = np.load(io.BytesIO(blob), allow_pickle=False)
        except Exception as exc:  # numpy's .npy parser on bad bytes
            fail(f"member {member} is not a numpy array ({_first_line(exc)})")
        if not isinstance(a, np.ndarray) or a.dtype.name != spec["dtype"] or list(a.shape) != spec["shape"]:
            fail(f"member {member} holds {getattr(a, 'dtype', '?')} {list(getattr(a, 'shape', ()))}, "
                 f"the header says {spec['dtype']} {spec['shape']}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            fail(f"member {member} has non-finite entries")
        arrays[name] = a
    return arrays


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
        fail(f"the stored model does not evaluate ({_first_line(exc)})")
    if not ok:
        fail("the stored model's prediction is not finite or differs from its CasADi export")


def load_model(path: str | Path):
    """Read a file written by ``save_model``: returns (model, extra). The model predicts
    identically; any problem with the file is a one-line ``ModelFileError``."""
    model, extra = load_estimator(path)
    _check_model(Path(path), model)
    return model, extra


def load_estimator(path: str | Path):
    """Read a file written by ``save_estimator`` (or ``save_model``): (estimator, extra), every
    check of ``load_model`` but the lifted model's (the caller checks what it expects). The
    archive's directory and then its header are checked before any array member is
    decompressed."""
    path = Path(path)
    try:
        check_file(path, MAX_FILE_BYTES)
    except InputFileError as exc:
        raise ModelFileError(path, exc.message) from None
    try:
        if not zipfile.is_zipfile(path):
            raise ModelFileError(path, "not a kcpmpc model file (not a ZIP archive)")
        with zipfile.ZipFile(path) as zf:
            infos = _open_archive(path, zf)
            header_text = _read_member(path, zf, infos["header.json"])
            try:
                header = loads(header_text, max_bytes=MAX_HEADER_BYTES, max_depth=MAX_HEADER_DEPTH)
            except ValueError as exc:
                raise ModelFileError(path, f"header.json: {exc}") from None
            _check_header(path, header)
            expected = _check_specs(path, header["arrays"], infos)
            arrays = _load_arrays(path, zf, expected, header["arrays"], infos)
    except ModelFileError:
        raise
    except OSError as exc:
        raise ModelFileError(path, f"cannot read the file ({exc.strerror or exc})") from None
    except Exception as exc:  # zipfile on a hostile directory raises many exception types
        raise ModelFileError(path, f"corrupt ZIP archive ({_first_line(exc)})") from None
    model_classes()  # the built-in classes registered
    reader = _Reader(path, arrays)
    model = reader.estimator(header["model"].get("estimator") if isinstance(header["model"], dict)
                             and set(header["model"]) == {"estimator"} else None, "model")
    unused = sorted(set(arrays) - reader.used)
    if unused:
        raise ModelFileError(path, f"array {unused[0]} is stored but not used")
    return model, header["extra"]
