"""Atomic, checked writes: a failure never destroys the previous file, stale temporary files are
removed, unwritable outputs are refused before any work, an unusable model cache is bypassed
with one warning, and a library planted in the compiled-function cache is never loaded."""
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from kcpmpc.core.atomic import OutputError, atomic_path, atomic_write, check_writable, clean_stale
from kcpmpc.app.cli import main
from kcpmpc.models.data import collect_random
from kcpmpc.models.lifting import make_model
from kcpmpc.models.modelfile import load_model, save_model
from kcpmpc.world.systems import Unicycle


@pytest.fixture
def readonly_dir(tmp_path):
    """A directory no new file can be created in: chmod 555, or for root (whom permissions do
    not stop) the kernel's sysfs, which refuses new files to everyone."""
    if os.geteuid() == 0:
        yield Path("/sys")
        return
    path = tmp_path / "ro"
    path.mkdir()
    path.chmod(0o555)
    yield path
    path.chmod(0o755)


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_failure_mid_write_keeps_the_previous_file(tmp_path):
    target = tmp_path / "result.json"
    target.write_text('{"old": true}')
    with pytest.raises(RuntimeError):
        with atomic_write(target) as f:
            f.write('{"new": ')
            raise RuntimeError("disk full, say")
    assert target.read_text() == '{"old": true}'
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]  # no temporary file left
    with atomic_write(target) as f:
        f.write('{"new": true}')
    assert json.loads(target.read_text()) == {"new": True}


def test_permissions_of_the_replaced_file_are_kept(tmp_path):
    target = tmp_path / "r.json"
    target.write_text("x")
    target.chmod(0o640)
    with atomic_write(target) as f:
        f.write("y")
    assert target.stat().st_mode & 0o777 == 0o640


def test_atomic_path_keeps_the_suffix_for_writers_that_choose_a_format(tmp_path):
    from matplotlib.figure import Figure

    fig = Figure()
    fig.add_subplot().plot([0, 1])
    with atomic_path(tmp_path / "fig.pdf") as tmp:
        assert tmp.suffix == ".pdf" and tmp.parent == tmp_path
        fig.savefig(tmp)
    assert (tmp_path / "fig.pdf").read_bytes().startswith(b"%PDF")


def test_stale_temporary_files_of_dead_processes_are_removed(tmp_path):
    stale = tmp_path / f".result.json.{dead_pid()}-0123abcd.tmp"
    live = tmp_path / f".other.json.{os.getpid()}-0123abcd.tmp"
    unrelated = tmp_path / ".hidden.tmp"
    for p in (stale, live, unrelated):
        p.write_text("partial")
    with atomic_write(tmp_path / "result.json") as f:
        f.write("{}")
    assert not stale.exists() and live.exists() and unrelated.exists()
    assert clean_stale(tmp_path) == 0


def test_save_model_replaces_atomically_and_refuses_before_writing(tmp_path):
    system = Unicycle()
    model = make_model("bilinear", system, 11).fit_trajectories(collect_random(system, 10, 20, seed=0))
    path = tmp_path / "m.kcp"
    save_model(model, path, extra={"v": 1})
    before = path.read_bytes()
    with pytest.raises(ValueError, match="finite"):
        save_model(model, path, extra={"v": float("inf")})
    assert path.read_bytes() == before and load_model(path)[1] == {"v": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.kcp"]


def test_check_writable_refuses_in_one_line(tmp_path, readonly_dir):
    (tmp_path / "file").write_text("x")
    cases = [(tmp_path, "is a directory"),
             (tmp_path / "missing" / "r.json", "does not exist"),
             (tmp_path / "file" / "r.json", "is not a directory"),
             (readonly_dir / "r.json", "cannot write in")]
    for path, message in cases:
        with pytest.raises(OutputError, match=message):
            check_writable(path)
    with pytest.raises(OutputError, match="exists and is not a directory"):
        check_writable(tmp_path / "file", directory=True)
    check_writable(tmp_path / "new" / "dir", directory=True)
    assert (tmp_path / "new" / "dir").is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "new"]  # probes removed


def test_cli_refuses_unwritable_outputs_before_any_work(tmp_path, readonly_dir, monkeypatch, capsys):
    cache = tmp_path / "cache"
    monkeypatch.setenv("KCPMPC_CACHE", str(cache))
    (tmp_path / "file").write_text("x")
    model = tmp_path / "m.kcp"
    system = Unicycle()
    save_model(make_model("bilinear", system, 11).fit_trajectories(collect_random(system, 10, 20, seed=0)),
               model)
    cases = [
        (["run", "single_obstacle", "--out", str(tmp_path)], "is a directory"),
        (["run", "single_obstacle", "--out", str(readonly_dir / "r.json")], "cannot write in"),
        (["run", "single_obstacle", "--plot", str(tmp_path / "missing" / "r.png")], "does not exist"),
        (["run", "single_obstacle", "--plot", str(tmp_path / "r.xyz")], "unknown figure format"),
        (["run", "single_obstacle", "--gif", str(tmp_path / "file" / "r.gif")], "is not a directory"),
        (["sweep", "single_obstacle", "--out", str(tmp_path / "file")], "exists and is not a directory"),
        (["demo", "--out", str(readonly_dir / "demo")], "cannot create the directory"),
        (["train", "--out", str(tmp_path)], "is a directory"),
        (["evaluate", str(model), "--json", str(tmp_path / "missing" / "e.json")], "does not exist"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (argv, err)
    assert not cache.exists()  # refused before any model was trained


@pytest.mark.parametrize("kind", ["a file", "read-only"])
def test_unusable_model_cache_is_warned_about_once_and_bypassed(kind, tmp_path, readonly_dir, monkeypatch):
    from kcpmpc.world.scenario import example_path, load_scenario
    from kcpmpc.pipeline.calibration import default_model

    if kind == "a file":
        cache = tmp_path / "cache"
        cache.write_text("not a directory")
    else:
        cache = readonly_dir / "kcpmpc-cache"
    monkeypatch.setenv("KCPMPC_CACHE", str(cache))
    scenario = load_scenario(example_path("single_obstacle"))
    quick = dict(n_episodes=10, steps=20, n_calibration=1, jobs=1, progress=False)
    with pytest.warns(RuntimeWarning, match="model cache bypassed") as record:
        model, cal = default_model(scenario, **quick)
        default_model(scenario, **quick)
    assert len([w for w in record if "bypassed" in str(w.message)]) == 1
    assert cal.one_step.n_samples_ > 0 and model.n_x_ == 3


def test_cli_warns_in_one_line_and_goes_on_with_an_unusable_cache(tmp_path, monkeypatch, capsys):
    cache = tmp_path / "cache"
    cache.write_text("x")
    monkeypatch.setenv("KCPMPC_CACHE", str(cache))
    from kcpmpc import pipeline
    from kcpmpc.pipeline import calibration
    real = calibration.default_model  # at quick sizes, where the command line looks it up (the layer's surface)
    quick = lambda s, **kw: real(s, **{**kw, "n_episodes": 10, "steps": 20, "n_calibration": 1, "jobs": 1,
                                   "progress": False})  # noqa: E731
    for where in (pipeline, calibration):
        monkeypatch.setattr(where, "default_model", quick)
    out = tmp_path / "r.json"
    # --horizon-wise: the calibrated (cached) default model even at confidence 0, which alone
    # trains the model without a calibration and so without the cache
    assert main(["run", "single_obstacle", "--confidence", "0", "--horizon-wise", "--out", str(out)]) == 0
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(warnings) == 1 and warnings[0].startswith("kcpmpc: warning: model cache bypassed")
    assert json.loads(out.read_text())["scenario"] == "single-obstacle"


# -- the compiled-function cache ------------------------------------------------------------------------
def _compiler():
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def test_planted_compiled_library_is_never_loaded(tmp_path, monkeypatch):
    if _compiler() is None:
        pytest.skip("no C compiler")
    from kcpmpc.control.mpc import MPC, MPCSettings
    from kcpmpc.world.obstacles import Circle

    system = Unicycle()
    model = make_model("bilinear", system, 11).fit_trajectories(collect_random(system, 10, 20, seed=0))
    monkeypatch.setenv("KCPMPC_CACHE", str(tmp_path / "cache"))
    marker = tmp_path / "marker"
    monkeypatch.setenv("KCPMPC_PAYLOAD_MARKER", str(marker))
    # a temporary folder on another file system (tmpfs) must not matter: the build is in the cache
    if os.path.isdir("/dev/shm"):
        monkeypatch.setattr(tempfile, "tempdir", "/dev/shm")

    def steps(compile):
        mpc = MPC(model, system, [Circle([0.0, 0.0], 0.3)], delta=0.05,
                  settings=MPCSettings(horizon=3, compile=compile))
        x, out = np.array([-1.0, 0.1, 0.0]), []
        for _ in range(3):
            s = mpc.step(x, [1.0, 0.0])
            out.append(s.inputs)
            x = system.step(x, s.u)
        return np.array(out)

    reference = steps(False)
    np.testing.assert_allclose(steps(True), reference, atol=1e-9)
    # the MPC's problem and its standstill probes' undamped one (``proximal_weight`` > 0)
    libs = sorted((tmp_path / "cache" / "compiled").glob("qp_data_*.so"))
    assert len(libs) == 2
    assert all(lib.with_suffix(".sha256").is_file() for lib in libs)
    assert (tmp_path / "cache" / "compiled").stat().st_mode & 0o077 == 0

    evil = tmp_path / "evil.c"
    evil.write_text('#include <stdio.h>\n#include <stdlib.h>\n'
                    '__attribute__((constructor)) static void payload(void) {\n'
                    '  FILE *f = fopen(getenv("KCPMPC_PAYLOAD_MARKER"), "w"); if (f) fclose(f); }\n')
    subprocess.run([_compiler(), "-shared", "-fPIC", "-o", str(tmp_path / "evil.so"), str(evil)],
                   check=True, capture_output=True)
    # planted over the cached library (the sidecar no longer matches), then with a matching
    # sidecar but writable by others: both rebuilt, never loaded
    for mode in (None, 0o666):
        for lib in libs:
            shutil.copy(tmp_path / "evil.so", lib)
            if mode is not None:
                import hashlib

                lib.with_suffix(".sha256").write_text(hashlib.sha256(lib.read_bytes()).hexdigest())
                lib.chmod(mode)
        np.testing.assert_allclose(steps(True), reference, atol=1e-9)
        assert not marker.exists()
        assert all(lib.read_bytes() != (tmp_path / "evil.so").read_bytes() for lib in libs)


def _build_once(cache: str, folder: str) -> float:
    """In a fresh process: ``cached_model`` of a fixed key; its build leaves a mark and waits
    until both processes have asked for the entry."""
    import os
    import time
    from pathlib import Path

    os.environ["KCPMPC_CACHE"] = cache
    from kcpmpc.safety.conformal import ConformalCalibrator
    from kcpmpc.models.data import collect_random
    from kcpmpc.models.lifting import make_model
    from kcpmpc.pipeline.cache import cached_model
    from kcpmpc.pipeline.calibration import Calibration
    from kcpmpc.world.systems import Unicycle

    here = Path(folder)

    def build():
        with open(here / "builds.txt", "a") as f:
            f.write("built\n")
        deadline = time.time() + 60
        while len(list(here.glob("asked-*"))) < 2 and time.time() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)  # the other process is now past its look-up (or waiting on the lock)
        system = Unicycle()
        model = make_model("bilinear", system, 5).fit_trajectories(collect_random(system, 3, 10))
        return model, Calibration(ConformalCalibrator().fit_scores([0.1, 0.2, 0.3]), None), {}

    (here / f"asked-{os.getpid()}").touch()
    model, _ = cached_model("lock-test", {"k": 1}, build, Calibration.from_dict)
    return float(model.A_.sum())


def test_processes_sharing_the_model_cache_build_an_entry_once(tmp_path):
    """Two processes ask for the same entry at once: one builds it under the entry's lock, the
    other waits and loads the stored one (the same numbers)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(2, mp_context=ctx) as pool:
        runs = [pool.submit(_build_once, str(tmp_path), str(tmp_path)) for _ in range(2)]
        a, b = (r.result(timeout=120) for r in runs)
    assert (tmp_path / "builds.txt").read_text() == "built\n" and a == b
