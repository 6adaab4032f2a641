"""Compiled CasADi functions for the MPC: C code generated, compiled with the system's C compiler,
cached on disk by the code's hash and verified before it is loaded (``compiled``), or built in
the background while CasADi's virtual machine runs (``compiling``: ``MPCSettings.compile``);
and any of them evaluated into numpy arrays without copies (``buffered``)."""
from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Optional, Sequence, Set

import casadi as ca
import numpy as np

__all__ = ["MAX_COMPILED_BYTES", "buffered", "c_compiler", "compiling", "compiled"]

log = logging.getLogger(__name__)


def buffered(fn: ca.Function) -> tuple:
    """Zero-copy evaluation of a CasADi Function into numpy arrays (``Function.buffer``):
    (inputs, outputs, evaluate, buffer), the arrays flat, of the inputs' and outputs' nonzeros;
    ``evaluate()`` reads the inputs and writes the outputs in place."""
    buf, evaluate = fn.buffer()
    args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
    outs = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
    for i, a in enumerate(args):
        buf.set_arg(i, memoryview(a))  # type: ignore[call-arg, arg-type]  # the stubs miss this overload
    for i, o in enumerate(outs):
        buf.set_res(i, memoryview(o))  # type: ignore[call-arg, arg-type]
    return args, outs, evaluate, buf


def c_compiler() -> Optional[str]:
    """The C compiler the MPC builds with: ``$CC``, else ``cc`` or ``gcc`` on the path."""
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


_told_no_compiler = False


#: generated C code beyond this size is not compiled (a long robot's many discs and slots: about
#: 5 MB, many minutes at -O1); the MPC then runs CasADi's virtual machine
MAX_COMPILED_BYTES = 2_000_000


def compiling(setting: Optional[bool], nlp: bool) -> bool:
    """Whether an MPC compiles its functions (``MPCSettings.compile``): True and False as given;
    None compiles the QP's data function when a C compiler is found and ``$KCPMPC_COMPILE`` is
    not ``0``, never the NLP's; without a compiler it logs once that the virtual machine runs."""
    global _told_no_compiler
    if setting is not None:
        return bool(setting)
    if nlp or os.environ.get("KCPMPC_COMPILE", "").strip() == "0":
        return False
    if c_compiler() is None:
        if not _told_no_compiler:
            log.info("no C compiler found; the MPC's data functions run on CasADi's virtual machine")
            _told_no_compiler = True
        return False
    return True


class _NotBuilt(Exception):
    """The C compiler is missing or failed (already logged)."""


def compiled(name: str, functions: Sequence[ca.Function], load: Callable[[str], Any], fallback: Any,
              wait: bool = True, level: str = "-O1"):
    """``functions`` as C code (CasADi ``CodeGenerator``) compiled to a shared library, cached in
    ``$KCPMPC_CACHE/compiled`` under the hash of the generated code, and ``load(path)`` of it
    (``external`` of a function, ``nlpsol`` of an NLP's functions); ``fallback`` when no
    compiler works or the code is larger than ``MAX_COMPILED_BYTES``. Built at the optimisation
    ``level``: the MPC builds the QP's data function, run at every step, at -O3, and the NLP's
    functions, whose build takes a minute at -O1, at -O1; the level is part of the cache key.

    A cached library is loaded only when verified, so a library planted in the cache is never
    loaded: the directory (created 0700), the library and its sidecar ``<name>.sha256`` must
    belong to this user and be writable by no one else, and the sidecar, written atomically after
    a build by this code, must hold the library's SHA-256. Anything else is rebuilt. (Whoever can
    write as this user can also run code as this user; nothing protects against that.) The build
    happens in the cache directory itself, so the final rename never crosses file systems; a
    cache that cannot be used is warned about and the library is built in a private temporary
    directory and loaded from there.

    ``wait`` False (``MPCSettings.compile`` None): a library not yet in the cache is not waited
    for: ``fallback`` is returned at once and the library is built for the processes after this
    one by a background thread (``_build_later``). A first build costs seconds of a core, which a
    short run (a calibration episode, a task of a few hundred steps) never pays back;
    the thread runs the compiler while this process goes on, and the process waits for it only
    at its exit."""
    from ..core import OutputError, atomic_path, atomic_write, cache_root

    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    for fn in functions:
        cg.add(fn)
    code = cg.dump()
    if len(code) > MAX_COMPILED_BYTES:   # minutes of the C compiler: the virtual machine instead
        log.info("the generated code of %s is %.1f MB (over %.1f MB); using CasADi's virtual machine",
                 name, len(code) / 1e6, MAX_COMPILED_BYTES / 1e6)
        return fallback
    root = cache_root() / "compiled"
    stem = f"{name}_{hashlib.sha256((level + code).encode()).hexdigest()[:16]}"
    lib, sidecar = root / f"{stem}.so", root / f"{stem}.sha256"

    def private(path: Path) -> bool:
        st = path.stat()
        return st.st_uid == os.getuid() and not st.st_mode & 0o022

    def build(out: Path) -> bool:
        compiler = c_compiler()
        if compiler is None:
            log.warning("no C compiler found; the MPC uses CasADi's virtual machine")
            return False
        src = out.with_suffix(".c")
        try:
            src.write_text(code)
            proc = subprocess.run([compiler, level, "-shared", "-fPIC", "-o", str(out), str(src)],
                                  capture_output=True, text=True)
        finally:
            src.unlink(missing_ok=True)
        if proc.returncode != 0:
            log.warning("compiling %s failed (%s); using CasADi's virtual machine", name,
                        proc.stderr.strip().splitlines()[-1:] or proc.returncode)
        return proc.returncode == 0

    try:
        root.mkdir(mode=0o700, parents=True, exist_ok=True)
        if not private(root):
            raise OutputError(f"{root} is not private to this user")
        if lib.is_file() and sidecar.is_file() and private(lib) and private(sidecar) and \
                sidecar.read_text().strip() == hashlib.sha256(lib.read_bytes()).hexdigest():
            return load(str(lib))

        def publish() -> bool:   # build into the cache: the library, then its sidecar
            try:
                with atomic_path(lib, 0o600) as tmp:
                    if not build(tmp):
                        raise _NotBuilt
            except _NotBuilt:
                return False
            with atomic_write(sidecar, permissions=0o600) as f:
                f.write(hashlib.sha256(lib.read_bytes()).hexdigest() + "\n")
            return True

        if not wait:
            _build_later(root / f".{stem}.building", publish)
            return fallback
        return load(str(lib)) if publish() else fallback
    except (OSError, OutputError) as exc:
        log.warning("the compiled-function cache %s is not usable (%s); building privately", root, exc)
    with tempfile.TemporaryDirectory() as private_dir:  # 0700; loaded before it is removed
        out = Path(private_dir) / f"{stem}.so"
        return load(str(out)) if build(out) else fallback


#: seconds after which a build marker left by a process that stopped is taken over
_STALE_BUILD_S = 600.0
_building: Set[str] = set()   # the markers this process builds


def _build_later(marker: Path, publish: Callable[[], bool]) -> None:
    """Run ``publish`` (a library's build into the cache) in a non-daemon thread, unless a build
    of it is already under way on this machine: one process holds ``marker`` (created
    exclusively, removed when its build ends; one older than ``_STALE_BUILD_S`` is taken over)."""
    if str(marker) in _building:
        return
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
    except FileExistsError:
        try:
            if time.time() - marker.stat().st_mtime < _STALE_BUILD_S:
                return   # another process builds it
            marker.unlink()
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
        except OSError:
            return
    except OSError:
        return
    os.close(fd)
    _building.add(str(marker))

    def run() -> None:
        try:
            publish()
        except Exception as exc:   # a failed background build only leaves the library unbuilt
            log.warning("building %s in the background failed (%s)", marker.name, exc)
        finally:
            marker.unlink(missing_ok=True)
            _building.discard(str(marker))

    threading.Thread(target=run, name=f"kcpmpc-build{marker.stem}", daemon=False).start()
