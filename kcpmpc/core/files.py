"""Reading untrusted files: one discipline for every file kcpmpc reads.

Every reader (scenarios, IR-SIM worlds, model files, recorded CSV/npz data) goes through the
same three steps, so that a hostile file costs bounded time and memory and fails in one line:

1. **size before parsing**: ``check_file`` refuses a path that is missing, not a regular file
   (a FIFO would block, a device never ends) or larger than the reader's limit, from ``stat``
   alone; ``read_bytes`` then reads at most that many bytes.
2. **structure during parsing**: JSON through ``kcpmpc.core.jsonsafe.loads`` (nesting measured
   on the raw text); YAML through ``load_yaml``, whose composer counts the nesting as it builds
   the node graph and refuses a document deeper than its limit (PyYAML's composer recurses once
   per level: 100,000 levels would be a ``RecursionError``), and whose aliases are bounded by
   expansion: the node count with every alias expanded (computed on the graph, linear time) must
   stay under ``max_nodes``, so a "billion laughs" file of a few anchors is refused at once;
   npz archives through ``load_npz``, which reads each member's ``.npy`` header (numpy's
   ``read_array_header``) and checks the declared shape and dtype against the limits before any
   data is decompressed, and refuses a member the reader does not use before reading it.
3. **numbers**: ``check_numbers`` walks parsed data once and refuses NaN and integers that do not
   fit a float (``kcpmpc.core.validation.check_number``), naming the field.

Every failure is an ``InputFileError`` (a ``ValueError``): ``"<file>: <field>: <problem>"`` on one
line, which the command line prints as ``kcpmpc: error: ...`` with exit status 2.
"""
from __future__ import annotations

import math
import os
import stat
import zipfile
from pathlib import Path
from typing import Any, Dict, Iterable, Optional

import numpy as np

from .validation import check_number, one_line

__all__ = ["MAX_EXPANSION", "EXPANSION_FLOOR", "InputFileError", "check_file", "read_bytes", "load_yaml", "check_numbers", "load_npz"]

#: an archive may declare at most this many times its own size uncompressed (plus
#: ``EXPANSION_FLOOR``): deflate reaches about 1000:1 on zeros, recorded numbers about 1:1
MAX_EXPANSION = 200
EXPANSION_FLOOR = 64 * 2**20

_HEADER_READERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}


class InputFileError(ValueError):
    """An input file kcpmpc refuses: one line naming the file (and the field) and the problem."""

    def __init__(self, path: Any, message: str, field: Optional[str] = None):
        self.path = None if path is None else str(path)
        self.field = field
        self.message = one_line(message)
        where = [p for p in (self.path, field) if p]
        super().__init__(one_line(": ".join([*where, str(message)])))


def check_file(path: str | Path, max_bytes: int) -> int:
    """The size in bytes of ``path``, a regular file of at most ``max_bytes`` (checked by
    ``stat``, before anything is read); else ``InputFileError``."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise InputFileError(path, "no such file") from None
    except OSError as exc:
        raise InputFileError(path, f"cannot read the file ({exc.strerror or type(exc).__name__})") from None
    if not stat.S_ISREG(st.st_mode):
        raise InputFileError(path, "not a regular file")
    if st.st_size > max_bytes:
        raise InputFileError(path, f"{st.st_size} bytes, more than the limit of {max_bytes}")
    return st.st_size


def read_bytes(path: str | Path, max_bytes: int) -> bytes:
    """The contents of a regular file of at most ``max_bytes`` (``check_file``); a file that grew
    past the limit while being read is refused too."""
    check_file(path, max_bytes)
    try:
        with open(path, "rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as exc:
        raise InputFileError(path, f"cannot read the file ({exc.strerror or type(exc).__name__})") from None
    if len(data) > max_bytes:
        raise InputFileError(path, f"more than the limit of {max_bytes} bytes")
    return data


def _bounded_loader(max_depth: int):
    import yaml

    class Loader(yaml.SafeLoader):
        """PyYAML's safe loader whose composer refuses nesting deeper than ``max_depth``."""

        depth = 0

        def compose_node(self, parent, index):
            self.depth += 1
            try:
                if self.depth > max_depth:
                    mark = self.peek_event().start_mark
                    raise InputFileError(None, f"line {mark.line + 1}: YAML nested more than "
                                         f"{max_depth} levels deep")
                return super().compose_node(parent, index)
            finally:
                self.depth -= 1

    return Loader


def _expanded_size(root, max_nodes: int) -> int:
    """Nodes of a YAML node graph with every alias expanded (a shared node counts once per
    reference), without recursion; stops past ``max_nodes``. A node reachable from itself (a
    recursive alias) is refused."""
    import yaml

    size: Dict[int, int] = {}
    stack = [(root, False)]
    on_path: set = set()
    while stack:
        node, done = stack.pop()
        key = id(node)
        if done:
            on_path.discard(key)
            children = _children(node, yaml)
            size[key] = min(1 + sum(size[id(c)] for c in children), max_nodes + 1)
            continue
        if key in size:
            continue
        if key in on_path:
            raise InputFileError(None, "a recursive YAML alias (a node that contains itself)")
        on_path.add(key)
        stack.append((node, True))
        stack.extend((c, False) for c in _children(node, yaml) if id(c) not in size)
    return size[id(root)]


def _children(node, yaml) -> list:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    return []


def load_yaml(text: bytes | str, *, max_bytes: int, max_depth: int, max_nodes: int) -> Any:
    """Parse one YAML document with PyYAML's safe loader (plain data only) after checking its size;
    nesting deeper than ``max_depth`` is refused while composing, and a node graph whose aliases
    expand to more than ``max_nodes`` nodes (or refer to themselves) is refused before any
    Python object is built. Raises ``InputFileError`` without a file name (the caller adds it)."""
    import yaml

    size = len(text.encode("utf-8", "surrogatepass")) if isinstance(text, str) else len(text)
    if size > max_bytes:
        raise InputFileError(None, f"{size} bytes, more than the limit of {max_bytes}")
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise InputFileError(None, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    loader = None
    try:
        loader = _bounded_loader(max_depth)(text)  # its reader already refuses control characters
        node = loader.get_single_node()
        if node is None:
            return None
        n = _expanded_size(node, max_nodes)
        if n > max_nodes:
            raise InputFileError(None, f"the YAML expands to more than {max_nodes} nodes (its aliases "
                                 f"repeat the anchored parts)")
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        raise InputFileError(None, f"not valid YAML: {one_line(str(exc))}") from None
    except RecursionError:
        raise InputFileError(None, "YAML nested too deeply") from None
    finally:
        if loader is not None:
            loader.dispose()


def check_numbers(value: Any, where: str = "", finite: bool = False) -> None:
    """Every number in parsed data (lists and dicts, walked without recursion) through
    ``check_number``: NaN and integers too large for a float are refused (+-inf too with
    ``finite``) as an ``InputFileError`` naming the field (``robot[0].goal[1]``)."""
    stack = [(value, where)]
    while stack:
        v, name = stack.pop()
        if isinstance(v, dict):
            stack.extend((c, f"{name}.{k}" if name else str(k)) for k, c in v.items())
        elif isinstance(v, (list, tuple)):
            stack.extend((c, f"{name}[{i}]") for i, c in enumerate(v))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            try:
                check_number(name or "value", v, finite=finite)
            except ValueError as exc:
                raise InputFileError(None, str(exc)) from None


def load_npz(path: str | Path, names: Iterable[str], *, max_bytes: int, max_array_bytes: int,
             max_total_bytes: int) -> Dict[str, np.ndarray]:
    """The arrays of an ``.npz`` archive whose members are among ``names`` (``<name>.npy``): the file
    size checked first; then, before any data is decompressed, every member's name (one the
    reader does not use is refused unread) and its ``.npy`` header: a plain dtype (no objects, so
    never a pickle), a declared size within ``max_array_bytes`` and, in all, ``max_total_bytes``
    and ``MAX_EXPANSION`` times the file's size (plus ``EXPANSION_FLOOR``): a small file never
    inflates to gigabytes. Each array is then read with ``allow_pickle=False``. Raises
    ``InputFileError``."""
    size = check_file(path, max_bytes)
    max_total_bytes = min(max_total_bytes, MAX_EXPANSION * size + EXPANSION_FLOOR)
    wanted = set(names)
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            if len(infos) > len(wanted):
                raise InputFileError(path, f"{len(infos)} members, the format has at most {len(wanted)}")
            specs = {}
            total = 0
            for info in infos:
                name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                if name not in wanted or name in specs:
                    raise InputFileError(path, f"unexpected member {info.filename!r}; the members are "
                                         f"{', '.join(sorted(wanted))}")
                with zf.open(info) as f:
                    version = np.lib.format.read_magic(f)
                    if version not in _HEADER_READERS:
                        raise InputFileError(path, f"member {name}: .npy format version {version} is not read")
                    shape, _, dtype = _HEADER_READERS[version](f)
                if dtype.hasobject or dtype.kind not in "biufU":
                    raise InputFileError(path, f"member {name}: dtype {dtype} is not a plain number "
                                         f"or text array")
                declared = math.prod(shape) * dtype.itemsize
                if declared > max_array_bytes:
                    raise InputFileError(path, f"member {name} declares {shape} {dtype} "
                                         f"({declared} bytes), more than the limit of {max_array_bytes}")
                total += declared
                if total > max_total_bytes:
                    raise InputFileError(path, f"the arrays declare more than {max_total_bytes} bytes in "
                                         f"all (the limit for a file of {size} bytes)")
                specs[name] = info
            out = {}
            for name, info in specs.items():
                with zf.open(info) as f:
                    out[name] = np.lib.format.read_array(f, allow_pickle=False)
            return out
    except InputFileError:
        raise
    except Exception as exc:  # zipfile, zlib and numpy's header parser raise many types on bad bytes
        raise InputFileError(path, f"not a readable .npz file ({type(exc).__name__}: "
                             f"{one_line(str(exc))})") from None
