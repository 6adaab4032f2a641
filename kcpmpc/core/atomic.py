"""Checked, atomic writes of every file kcpmpc produces (results, figures, models, the caches).

* ``check_writable(path)``: called on every output path before any work starts, so that a
  read-only directory, a directory given as a file target or a missing parent directory is one
  ``OutputError`` line instead of a traceback after the run.
* ``atomic_write(path)`` / ``atomic_path(path)``: the data goes to a temporary file in the target's
  own directory (so the rename never crosses file systems), is flushed and ``fsync``-ed, then
  ``os.replace``-d over the target. A failure at any point (an exception, a full disk) removes the
  temporary file and leaves the previous target untouched; a killed process leaves its temporary
  file behind, and the next write to the same directory removes it (``clean_stale``).

Temporary files are named ``.<target name>.<pid>-<random>.tmp<suffix>``: hidden, tied to the
process that wrote them (a file whose process is gone is stale) and ending in the target's
suffix, for writers that choose the format from the name (matplotlib, pillow).

* ``exclusive(path)``: one process at a time between looking an entry up and storing it (the
  model cache), so processes that share a cache build each entry once.
* ``cache_root()``: the one directory of kcpmpc's caches (the model cache, the compiled
  functions), ``$KCPMPC_CACHE`` or ``~/.cache/kcpmpc``; ``code_digest(source)`` the hash of what
  Python code does (its syntax tree without docstrings; comments never reach it), which the
  caches' keys use so that editing prose invalidates nothing.
"""
from __future__ import annotations

import ast
import contextlib
import functools
import hashlib
import json
import os
import re
import secrets
from pathlib import Path
from typing import IO, Iterable, Iterator, Tuple

__all__ = ["OutputError", "check_writable", "atomic_write", "atomic_path", "clean_stale", "exclusive",
           "cache_root", "code_digest", "package_digest"]

_TMP = re.compile(r"^\..+\.(?P<pid>\d+)-[0-9a-f]{8}\.tmp")


class OutputError(ValueError):
    """An output that cannot be written: one line naming the path and the reason."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


def _reason(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_writable(path: str | Path, directory: bool = False, inputs: Iterable[str | Path | None] = (),
                   force: bool = False) -> Path:
    """Refuse ``path`` unless a file (or, with ``directory``, files inside it) can be written
    there: the parent must exist and accept a new file, and a file target must not be a
    directory. A missing ``directory`` is created. Writes and removes a probe file, which is the
    only test that also holds for root, ACLs and read-only mounts. A file target is also
    refused when it is one of the command's ``inputs`` (the same file, through any link), when
    it exists but is not a regular file (a FIFO, a device, a socket: never replaced), and, unless
    ``force``, when it is a symlink whose target is outside its folder (``atomic_path`` writes
    through a symlink: it replaces the target). Returns ``Path(path)``."""
    path = Path(path)
    if not directory:
        for source in inputs:
            if source is not None and _same_file(path, Path(source)):
                raise OutputError(f"{path}: is also an input of this command ({source}); "
                                  f"write the output elsewhere")
        if os.path.lexists(path):
            target = Path(os.path.realpath(path))
            if target.exists() and not target.is_file() and not target.is_dir():
                raise OutputError(f"{path}: exists and is not a regular file; it is never replaced")
            if (path.is_symlink() and not force
                    and target.parent != Path(os.path.realpath(path.parent))):
                raise OutputError(f"{path}: is a symlink out of its folder (to {target}); pass "
                                  f"--force to write through it")
    if directory:
        if path.exists() and not path.is_dir():
            raise OutputError(f"{path}: exists and is not a directory")
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{path}: cannot create the directory ({_reason(exc)})") from None
        where = path
    else:
        if path.is_dir():
            raise OutputError(f"{path}: is a directory, not a file")
        where = path.parent
        if not where.exists():
            raise OutputError(f"{path}: the directory {where} does not exist")
        if not where.is_dir():
            raise OutputError(f"{path}: {where} is not a directory")
    try:
        probe = where / _tmp_name(path)
        probe.open("xb").close()
        probe.unlink()
    except OSError as exc:
        raise OutputError(f"{path}: cannot write in {where} ({_reason(exc)})") from None
    return path


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


def clean_stale(directory: str | Path) -> int:
    """Remove the temporary files of dead processes in ``directory``; returns how many."""
    removed = 0
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return 0
    for entry in entries:
        m = _TMP.match(entry.name)
        if m and not _alive(int(m["pid"])):
            with contextlib.suppress(OSError):
                os.unlink(entry.path)
                removed += 1
    return removed


def _new_file_mode(target: Path) -> int:
    """The target's own permissions when it exists (without setuid, setgid and sticky bits: a
    new file never inherits privileges), else the umask's default for a new file."""
    try:
        return target.stat().st_mode & 0o777
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


_NAME_MAX = 255


def _tmp_name(path: Path) -> str:
    """``.<name>.<pid>-<random>.tmp<suffix>``, the name cut so that the whole fits the file
    system's 255 bytes whatever the target's (valid) name."""
    suffix = path.suffix if len(path.suffix.encode()) <= 16 else ""
    tail = f".{os.getpid()}-{secrets.token_hex(4)}.tmp{suffix}"
    room = _NAME_MAX - 1 - len(tail.encode())
    name = path.name.encode()[:room].decode("utf-8", "ignore")
    return f".{name}{tail}"


@contextlib.contextmanager
def atomic_path(path: str | Path, mode: int | None = None) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to by name; renamed over ``path`` when the block
    ends without an exception (after an fsync), removed otherwise. The file gets permissions
    ``mode``, by default those of the file it replaces (or the umask's for a new one). A symlink
    to a regular file is written through: its target is replaced atomically and the link kept;
    an existing target that is not a regular file (a FIFO, a device) is refused. OS errors
    become ``OutputError``."""
    path = Path(path)
    if path.is_symlink():
        path = Path(os.path.realpath(path))
    if path.exists() and not path.is_file():
        raise OutputError(f"{path}: exists and is not a regular file; it is never replaced")
    where = path.parent
    clean_stale(where)
    tmp = where / _tmp_name(path)
    try:
        tmp.open("xb").close()
    except OSError as exc:
        raise OutputError(f"{path}: cannot write in {where} ({_reason(exc)})") from None
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, _new_file_mode(path) if mode is None else mode)
        os.replace(tmp, path)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write the file ({_reason(exc)})") from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()
    with contextlib.suppress(OSError):  # make the rename itself durable (POSIX only)
        fd = os.open(where, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w", encoding: str | None = "utf-8",
                 permissions: int | None = None) -> Iterator[IO]:
    """``open(path, mode)`` made atomic: the file object writes a temporary file that replaces
    ``path`` only once the block has finished and the data is flushed (``permissions`` as
    ``atomic_path``'s ``mode``)."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write writes whole files: mode 'w' or 'wb', got {mode!r}")
    with atomic_path(path, permissions) as tmp:
        with open(tmp, mode, encoding=None if "b" in mode else encoding) as f:
            yield f
            f.flush()


@contextlib.contextmanager
def exclusive(path: Path) -> Iterator[None]:
    """Hold an exclusive advisory lock (``flock``) on ``<path>.lock`` for the block: a second
    process entering with the same path waits until the first leaves (the lock goes with the
    process if it dies). Nothing is ever written to the lock file, which is opened without
    following a symlink; where locks are unavailable (no ``fcntl``, a file system refusing them,
    a directory that cannot be written) the block runs unlocked: the writes stay atomic, at worst
    two processes build the same entry."""
    try:
        import fcntl
        fd = os.open(f"{path}.lock", os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o600)
    except (ImportError, OSError):
        yield
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError:
            pass
        yield
    finally:
        os.close(fd)


def cache_root() -> Path:
    """The root of kcpmpc's caches: ``$KCPMPC_CACHE``, else (unset or empty, as the XDG base
    directory specification treats its variables) ``~/.cache/kcpmpc``."""
    return Path(os.environ.get("KCPMPC_CACHE") or Path.home() / ".cache" / "kcpmpc")


class _NoDocstrings(ast.NodeTransformer):
    def visit_Expr(self, node: ast.Expr) -> ast.AST | None:
        """A statement that is a bare string (a docstring) does nothing: dropped."""
        if isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            return None
        return node


def code_digest(source: str) -> str:
    """SHA-256 (16 hex digits) of Python source's behaviour: ``ast.dump`` of its syntax tree
    without positions and without docstrings (every bare string statement); comments and
    formatting never reach the tree. A changed number, name or operator changes it."""
    tree = _NoDocstrings().visit(ast.parse(source))
    return hashlib.sha256(ast.dump(tree, include_attributes=False).encode()).hexdigest()[:16]


_HEX16 = re.compile(r"[0-9a-f]{16}")


@functools.lru_cache(maxsize=8)
def package_digest(exclude: Tuple[str, ...] = ()) -> str:
    """SHA-256 (16 hex digits) of the behaviour of every module of the kcpmpc package: each
    ``.py`` file's path relative to the package with its ``code_digest``, the shipped examples'
    folder and the file names in ``exclude`` left out. Edits to docstrings and comments keep it;
    computed once per process (the code does not change under it). Parsing every module takes
    about a second of CPU, so each file's ``code_digest`` is kept in ``code_digests.json`` under
    ``cache_root()`` by the SHA-256 of the file's bytes (only the current files' entries; an
    entry that is not 16 hex digits, or a memo that cannot be read or written, is recomputed)."""
    root = Path(__file__).resolve().parents[1]
    memo_path = cache_root() / "code_digests.json"
    try:
        memo = json.loads(memo_path.read_text(encoding="utf-8"))
        memo = {k: v for k, v in memo.items() if isinstance(v, str) and _HEX16.fullmatch(v)} \
            if isinstance(memo, dict) else {}
    except (OSError, ValueError):
        memo = {}
    used, h = {}, hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root)
        if rel.parts[0] == "examples" or path.name in exclude:
            continue
        data = path.read_bytes()
        key = hashlib.sha256(data).hexdigest()
        digest = memo.get(key) or code_digest(data.decode("utf-8"))
        used[key] = digest
        h.update(rel.as_posix().encode() + b"\0" + digest.encode())
    if any(k not in memo for k in used):
        try:
            memo_path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_write(memo_path, permissions=0o600) as f:
                json.dump({**memo, **used} if len(memo) < 4 * len(used) else used, f)
        except OSError:
            pass
    return h.hexdigest()[:16]

