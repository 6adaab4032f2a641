"""The model file's archive (``.kcp``, ``kcpmpc.models.modelfile``): its limits and the light reader
that checks it, data only, before any estimator is rebuilt.

``read_model_archive`` checks, in order and before anything the checks do not need is
decompressed: the file's size (``check_file``); the ZIP directory (no member twice, a
``header.json``, every member's declared size within its limit and, in all, within
``MAX_TOTAL_BYTES`` and ``MAX_EXPANSION`` times the file's size); the header (size, nesting,
format, version, keys, ``extra``'s nesting and its SHA-256 over ``canonical_json``); the arrays'
declarations against the directory (an undeclared member is refused unread); then each array's
SHA-256, dtype, shape and finiteness. It needs numpy and the standard library only, so the command
line runs it before it imports the scientific stack; ``kcpmpc.models.modelfile.load_estimator``
rebuilds the estimator from what it returns. Every failure is a ``ModelFileError``: one line.
"""
from __future__ import annotations

import hashlib
import io
import json
import logging
import math
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, NoReturn

import numpy as np

from .files import EXPANSION_FLOOR, MAX_EXPANSION, InputFileError, check_file
from .jsonsafe import loads, value_depth
from .validation import is_number

__all__ = ["ModelFileError", "ModelArchive", "read_model_archive", "canonical_json", "MODEL_FORMAT",
           "MODEL_VERSION", "MODEL_READ_VERSIONS", "MAX_MODEL_BYTES", "MAX_HEADER_BYTES", "MAX_HEADER_DEPTH",
           "MAX_EXTRA_DEPTH", "MAX_ARRAYS", "MAX_ARRAY_BYTES", "MAX_TOTAL_BYTES", "MODEL_DTYPES", "first_line"]

MODEL_FORMAT, MODEL_VERSION = "kcpmpc-model", 3
MODEL_READ_VERSIONS = (2, 3)  # version 2: the same, without extra_sha256
MAX_MODEL_BYTES = 2**30
MAX_HEADER_BYTES = 16 * 2**20
MAX_HEADER_DEPTH = 64
MAX_EXTRA_DEPTH = 16
MAX_ARRAYS = 4096
MAX_ARRAY_BYTES = 256 * 2**20
MAX_TOTAL_BYTES = 2**30
_NPY_HEADER_BYTES = 65_536  # an .npy member's own header (numpy's limit of its length)
MODEL_DTYPES = ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
           "float32", "float64")
_HEADER_KEYS = {"format", "version", "model", "arrays", "extra", "extra_sha256"}
_ARRAY_NAME = re.compile(r"^a[0-9]{1,6}$")
_LOG = logging.getLogger("kcpmpc.models.modelfile")


class ModelFileError(ValueError):
    """A model file that is not a valid kcpmpc model: one line naming the file and the problem."""

    def __init__(self, path, message: str):
        self.path = str(path)
        self.message = " ".join(str(message).split())
        super().__init__(f"model file {self.path}: {self.message}")


def canonical_json(value: Any) -> bytes:
    """The one byte form of a JSON value that its checksums are taken of: sorted keys, no
    whitespace, finite numbers only (``ValueError`` otherwise)."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def first_line(exc: BaseException) -> str:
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
        raise ModelFileError(path, f"corrupt ZIP archive ({first_line(exc)})") from None
    if len(blob) != info.file_size:
        raise ModelFileError(path, f"member {info.filename} does not have the size its directory entry says")
    return blob


def _check_header(path: Path, header: Any) -> None:
    def fail(message: str) -> NoReturn:
        raise ModelFileError(path, message)

    if not isinstance(header, dict):
        fail(f"header.json must be a JSON object, got {type(header).__name__}")
    if header.get("format") != MODEL_FORMAT:
        fail(f"not a kcpmpc model file (format {header.get('format')!r})")
    version = header.get("version")
    if type(version) is not int or version not in MODEL_READ_VERSIONS:
        fail(f"format version {version!r}; this kcpmpc reads versions "
             f"{', '.join(map(str, MODEL_READ_VERSIONS))}")
    keys = _HEADER_KEYS if version == MODEL_VERSION else _HEADER_KEYS - {"extra_sha256"}
    if set(header) != keys:
        missing, unknown = sorted(keys - set(header)), sorted(set(header) - keys)
        fail(f"header.json: missing key {missing[0]!r}" if missing else
             f"header.json: unknown key {unknown[0]!r}")
    if not isinstance(header["extra"], dict):
        fail(f"header.json: extra must be an object, got {type(header['extra']).__name__}")
    if value_depth(header["extra"], MAX_EXTRA_DEPTH) > MAX_EXTRA_DEPTH:
        fail(f"header.json: extra is nested more than {MAX_EXTRA_DEPTH} levels deep")
    if version != MODEL_VERSION:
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
                or spec["dtype"] not in MODEL_DTYPES or not isinstance(spec["shape"], list)
                or len(spec["shape"]) > 32
                or not all(is_number(n) and isinstance(n, int) and 0 <= n <= MAX_ARRAY_BYTES
                           for n in spec["shape"])
                or not isinstance(spec["sha256"], str)):
            fail(f"header.json: arrays.{name} must be {{dtype (one of {', '.join(MODEL_DTYPES)}), "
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
            fail(f"member {member} is not a numpy array ({first_line(exc)})")
        if not isinstance(a, np.ndarray) or a.dtype.name != spec["dtype"] or list(a.shape) != spec["shape"]:
            fail(f"member {member} holds {getattr(a, 'dtype', '?')} {list(getattr(a, 'shape', ()))}, "
                 f"the header says {spec['dtype']} {spec['shape']}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            fail(f"member {member} has non-finite entries")
        arrays[name] = a
    return arrays


@dataclass(frozen=True)
class ModelArchive:
    """A model file's checked contents: its header (``model``, ``extra``, ...) and its arrays by name."""

    path: Path
    header: dict
    arrays: Dict[str, np.ndarray]


def read_model_archive(path: str | Path) -> ModelArchive:
    """The checked header and arrays of a model file (module docstring); ``ModelFileError`` else."""
    path = Path(path)
    try:
        check_file(path, MAX_MODEL_BYTES)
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
        raise ModelFileError(path, f"corrupt ZIP archive ({first_line(exc)})") from None
    return ModelArchive(path, header, arrays)
