"""Hostile input files and outputs (issue 28): every case reproduced from the command line is one
line on stderr and exit status 2 (the cache: a warning and a rebuild), found before any work."""
import hashlib
import json
import os
import zipfile

import numpy as np
import pytest

from kcpmpc.app.cli import main
from kcpmpc.core import InputFileError, check_number, format_number, load_npz, load_yaml
from kcpmpc.models.data import DataFileError, Trajectories
from kcpmpc.world import example_path
from kcpmpc.world.systems import Unicycle

HUGE = int("9" * 400)
WORLD = example_path("single_obstacle").parent / "irsim" / "diff_static.yaml"


def refused(capsys, argv, *fragments):
    """``kcpmpc argv`` exits 2 with one line on stderr containing every fragment."""
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("kcpmpc: error: "), err
    for fragment in fragments:
        assert fragment in err, err
    return err


def scenario(tmp_path, **changes):
    data = json.loads(example_path("single_obstacle").read_text())
    data.update(changes)
    path = tmp_path / "s.json"
    path.write_text(json.dumps(data))
    return path


# -- numbers ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("value", [HUGE, -HUGE, 10 ** 5000], ids=["huge", "-huge", "5001 digits"])
def test_an_integer_too_big_for_a_float_is_one_message(value):
    for integer in (False, True):
        with pytest.raises(ValueError, match=r"^x: must be finite .* an integer of about \d+ digits$"):
            check_number("x", value, integer=integer, at_least=1)


@pytest.mark.parametrize("field", ["max_steps", "tolerance", "agent_radius"])
def test_a_scenario_number_too_big_for_a_float(tmp_path, capsys, field):
    refused(capsys, ["run", scenario(tmp_path, **{field: HUGE})], "s.json", field, "must be finite")


def test_a_param_too_big_for_a_float_and_param_dt(tmp_path, capsys):
    out = tmp_path / "m.kcp"
    refused(capsys, ["train", "--system", "bicycle", "--param", f"wheelbase={HUGE}", "--out", out],
            "wheelbase: must be finite")
    refused(capsys, ["train", "--param", "dt=0.05", "--out", out], "--param dt", "--dt")
    refused(capsys, ["train", "--dt", "1e300", "--out", out], "dt: must be > 0 and <= 60")
    assert not out.exists()


@pytest.mark.parametrize("seed", ["-1", "99999999999999999999", "x"])
def test_a_bad_seed_names_the_option(tmp_path, capsys, seed):
    refused(capsys, ["train", "--seed", seed, "--out", tmp_path / "m.kcp"], "--seed", "[0, 4294967295]")


def test_a_confidence_is_never_rounded_to_one():
    assert format_number(0.9999999999999999) == "0.9999999999999999"
    assert format_number(0.98) == "0.98" and format_number(1e-300) == "1e-300"
    assert float(format_number(0.1 + 0.2)) == 0.1 + 0.2


def test_an_empty_cache_variable_is_unset(monkeypatch, tmp_path):
    from kcpmpc.core import cache_root
    monkeypatch.setenv("KCPMPC_CACHE", "")
    assert cache_root() == tmp_path.home() / ".cache" / "kcpmpc"
    monkeypatch.setenv("KCPMPC_CACHE", str(tmp_path))
    assert cache_root() == tmp_path


# -- recorded data ----------------------------------------------------------------------------------
HEADER = "episode,x,y,theta,v,omega\n"


def test_a_huge_episode_id_a_bom_and_a_huge_cell(tmp_path):
    system = Unicycle()
    path = tmp_path / "d.csv"
    path.write_text(HEADER + f"{10**30},0,0,0,0.1,0\n{10**30},0,0,0,,\n")
    with pytest.raises(DataFileError, match="line 2, column 'episode': must be an integer of at most 2"):
        Trajectories.load(path, system)
    path.write_text("\ufeff" + HEADER + "0,0,0,0,0.1,0\n0,0.01,0,0,,\n", encoding="utf-8")
    assert Trajectories.load(path, system).n_samples == 1
    path.write_text(HEADER + "0," + "1" * 200_000 + ",0,0,0.1,0\n")
    with pytest.raises(DataFileError, match="d.csv: not readable as CSV .*field larger than field limit"):
        Trajectories.load(path, system)


def test_a_data_file_over_its_size_limit_is_refused_unread(tmp_path, monkeypatch):
    import kcpmpc.core.formats as formats   # the limit's one definition, read by the light reader
    path = tmp_path / "d.csv"
    path.write_text(HEADER + "0,0,0,0,0.1,0\n" * 100)
    monkeypatch.setattr(formats, "MAX_CSV_BYTES", 1000)
    with pytest.raises(DataFileError, match=r"d.csv: \d+ bytes, more than the limit of 1000"):
        Trajectories.load(path, Unicycle())
    fifo = tmp_path / "f.csv"
    os.mkfifo(fifo)
    with pytest.raises(DataFileError, match="f.csv: not a regular file"):
        Trajectories.load(fifo, Unicycle())


def _npy_header_only(shape, dtype="<f8") -> bytes:
    """A .npy member that declares ``shape`` but holds no data (200 bytes whatever the shape)."""
    import io
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def test_an_npz_declaring_a_huge_array_or_an_unused_member(tmp_path):
    path = tmp_path / "d.npz"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("states.npy", _npy_header_only((10**6, 10**6)))
    with pytest.raises(InputFileError, match=r"member states declares \(1000000, 1000000\) float64"):
        load_npz(path, ["states"], max_bytes=2**20, max_array_bytes=2**30, max_total_bytes=2**30)
    with pytest.raises(DataFileError, match="member states declares"):
        Trajectories.load(path, Unicycle())
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("states.npy", _npy_header_only((2, 3)))
        zf.writestr("padding.npy", b"never read")
    with pytest.raises(DataFileError, match="unexpected member 'padding.npy'"):
        Trajectories.load(path, Unicycle())


def test_a_small_npz_cannot_inflate_past_its_expansion_limit(tmp_path):
    path = tmp_path / "z.npz"
    np.savez_compressed(path, states=np.zeros((4096, 4096)))  # 128 MiB of zeros in ~130 KB
    with pytest.raises(InputFileError, match="the limit for a file of"):
        load_npz(path, ["states"], max_bytes=2**30, max_array_bytes=2**30, max_total_bytes=2**30)


# -- YAML and world files ---------------------------------------------------------------------------
def test_yaml_nesting_and_aliases_are_bounded():
    with pytest.raises(InputFileError, match="nested more than 32 levels"):
        load_yaml("a: " + "[" * 100_000 + "]" * 100_000, max_bytes=10**6, max_depth=32, max_nodes=1000)
    laughs = "a0: &a0 [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]\n" for i in range(1, 10))
    with pytest.raises(InputFileError, match="expands to more than 1000 nodes"):
        load_yaml(laughs, max_bytes=10**6, max_depth=32, max_nodes=1000)
    with pytest.raises(InputFileError, match="recursive YAML alias"):
        load_yaml("&a [*a]", max_bytes=10**6, max_depth=32, max_nodes=1000)
    # aliases within the bound are read as PyYAML reads them
    text = "base: &b {r: 0.1}\none: *b\ntwo: *b\n"
    import yaml
    assert load_yaml(text, max_bytes=100, max_depth=4, max_nodes=100) == yaml.safe_load(text)


def _world(tmp_path, edit, prefix=""):
    import yaml
    spec = yaml.safe_load(WORLD.read_text())
    edit(spec)
    path = tmp_path / "w.yaml"
    path.write_text(prefix + yaml.safe_dump(spec))
    return path


@pytest.mark.parametrize("edit, fragment", [
    (lambda s: s["robot"][0].__setitem__("goal", [float("nan"), 1.0, 0.0]), "robot[0].goal[0]: must be finite"),
    (lambda s: s["world"].__setitem__("step_time", HUGE), "world.step_time: must be finite"),
    (lambda s: s["obstacle"].append({"number": 100_000, "shape": {"name": "circle", "radius": 0.1}}),
     "obstacle[7].number: must be >= 0 and <= 1000"),
    (lambda s: s["obstacle"].extend([{"number": 600, "shape": {"name": "circle"}}] * 2),
     "more than the limit of 1000 obstacles"),
])
def test_a_hostile_world_is_one_line_before_irsim_reads_it(tmp_path, capsys, edit, fragment):
    refused(capsys, ["run", _world(tmp_path, edit)], "w.yaml", fragment)


def test_a_deep_or_laughing_world_is_one_line(tmp_path, capsys):
    deep = "a: " + "[" * 100_000 + "]" * 100_000 + "\n"
    refused(capsys, ["run", _world(tmp_path, lambda s: None, deep)], "w.yaml: line 1: YAML nested")
    laughs = "a0: &a0 [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]\n" for i in range(1, 10))
    refused(capsys, ["run", _world(tmp_path, lambda s: None, laughs)], "w.yaml: the YAML expands")


# -- model archives ---------------------------------------------------------------------------------
def _archive(path, members):
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, blob in members.items():
            zf.writestr(name, blob)
    return path


def _edit_header(path, change):
    """Rewrite a model archive with ``change(header)`` applied to its header.json, every other
    member as it was (a hand edit: no checksum recomputed)."""
    with zipfile.ZipFile(path) as zf:
        members = {name: zf.read(name) for name in zf.namelist()}
    header = json.loads(members["header.json"])
    change(header)
    members["header.json"] = json.dumps(header).encode()
    return _archive(path, members)


def test_a_model_zip_bomb_or_huge_header_is_refused_from_the_directory(tmp_path, capsys):
    from kcpmpc.models import ModelFileError, load_model
    bomb = _archive(tmp_path / "bomb.kcp", {"header.json": b"{}", "arrays/a0.npy": bytes(200 * 2**20)})
    assert bomb.stat().st_size < 2**20
    with pytest.raises(ModelFileError, match="bytes uncompressed, more than the limit of .* for a file of"):
        load_model(bomb)
    header = _archive(tmp_path / "header.kcp", {"header.json": b" " * (60 * 2**20) + b"{}"})
    refused(capsys, ["evaluate", header], "header.kcp", "member header.json is 62914562 bytes, more than")


def test_a_model_member_is_checked_against_its_declared_size_before_it_is_read(tmp_path):
    from kcpmpc.models import ModelFileError, canonical_json, load_model
    header = {"format": "kcpmpc-model", "version": 3, "model": {}, "extra": {},
              "extra_sha256": hashlib.sha256(canonical_json({})).hexdigest(),
              "arrays": {"a0": {"dtype": "float64", "shape": [2], "sha256": "0" * 64}}}
    path = _archive(tmp_path / "m.kcp", {"header.json": json.dumps(header),
                                         "arrays/a0.npy": bytes(10 * 2**20)})
    with pytest.raises(ModelFileError, match="not the size of the float64 \\[2\\] array the header declares"):
        load_model(path)
    header["arrays"]["a0"]["shape"] = [10**12, 10**12]
    _archive(path, {"header.json": json.dumps(header), "arrays/a0.npy": b"x"})
    with pytest.raises(ModelFileError, match="arrays.a0 must be"):
        load_model(path)


# -- calibrations in model and cache files ----------------------------------------------------------
def _calibration_record():
    from kcpmpc.pipeline import Calibration
    from kcpmpc.safety import ConformalCalibrator
    from kcpmpc.pipeline.calibration import DeployedCalibration
    cal = Calibration(ConformalCalibrator().fit_scores(np.linspace(0.0, 0.1, 200)))
    cal.deployed["0.9"] = DeployedCalibration(0.9, 0.05, ConformalCalibrator().fit_scores(np.full(60, 0.01)),
                                              [(0.05, 0.04)], True)
    return cal.to_dict()


@pytest.mark.parametrize("edit, fragment", [
    (lambda d: d.__setitem__("deployed", []), None),
    (lambda d: d["deployed"][0].pop("delta"), "calibration.deployed[0]: missing key 'delta'"),
    (lambda d: d["deployed"][0].__setitem__("delta", float("inf")), "calibration.deployed[0].delta: must be finite"),
    (lambda d: d["deployed"][0].__setitem__("delta", HUGE), "calibration.deployed[0].delta: must be finite"),
    (lambda d: d["deployed"][0].__setitem__("confidence", 1.0), "deployed[0].confidence: must be >= 0 and < 1"),
    (lambda d: d["deployed"][0].__setitem__("converged", "yes"), "converged: must be true or false"),
    (lambda d: d["deployed"][0].__setitem__("iterations", [[1]]), "iterations[0]: needs 2 numbers"),
    (lambda d: d.__setitem__("scores", [-1.0, 0.5]), "calibration.scores: must be >= 0"),
    (lambda d: d.__setitem__("scores", "x"), "calibration: "),
    (lambda d: d.__setitem__("deployed", {}), "calibration.deployed: must be a list"),
    (lambda d: d.__setitem__("runs", []), "calibration.runs: must be an object"),
    (lambda d: d.__setitem__("surprise", 1), "calibration: unknown key 'surprise'"),
])
def test_a_stored_calibration_is_read_against_its_schema(edit, fragment):
    from kcpmpc.pipeline import Calibration
    d = _calibration_record()
    edit(d)
    if fragment is None:
        assert Calibration.from_dict(d).at(0.9) is None
        return
    with pytest.raises(ValueError) as info:
        Calibration.from_dict(d)
    assert fragment in str(info.value) and "\n" not in str(info.value), info.value


def test_the_cache_rebuilds_an_entry_with_another_key_or_an_edited_calibration(tmp_path, monkeypatch,
                                                                             unicycle_bilinear):
    from kcpmpc.models import load_model, save_model
    from kcpmpc.pipeline import Calibration
    from kcpmpc.pipeline.cache import cached_model
    monkeypatch.setenv("KCPMPC_CACHE", str(tmp_path))
    builds = []

    def build():
        builds.append(1)
        return unicycle_bilinear, Calibration.from_dict(_calibration_record()), {}

    cached_model("m", {"k": 1}, build, Calibration.from_dict)
    cached_model("m", {"k": 1}, build, Calibration.from_dict)
    assert len(builds) == 1
    (entry,) = tmp_path.glob("m-*.kcp")
    model, extra = load_model(entry)
    save_model(model, entry, extra={**extra, "key": {"k": 2}})  # another model under this name
    with pytest.warns(RuntimeWarning, match="stored key is not the key"):
        cached_model("m", {"k": 1}, build, Calibration.from_dict)
    assert len(builds) == 2
    _edit_header(entry, lambda h: h["extra"]["calibration"]["deployed"][0].update(delta=0.0))
    with pytest.warns(RuntimeWarning, match="does not match its SHA-256"):
        cached_model("m", {"k": 1}, build, Calibration.from_dict)
    assert len(builds) == 3 and load_model(entry)[1]["calibration"]["deployed"][0]["delta"] == 0.05


def test_an_edited_calibration_in_a_model_file_is_refused_and_version_2_still_reads(tmp_path, capsys,
                                                                                  unicycle_bilinear):
    from kcpmpc.models import load_model, save_model
    path = tmp_path / "m.kcp"
    save_model(unicycle_bilinear, path, extra={"calibration": _calibration_record()})
    _edit_header(path, lambda h: h["extra"]["calibration"]["deployed"][0].update(delta=0.0))
    refused(capsys, ["evaluate", path], "m.kcp: extra (the calibration and settings) does not match its SHA-256")

    def version_2(header):
        header["version"] = 2
        del header["extra_sha256"]
    save_model(unicycle_bilinear, path, extra={"calibration": _calibration_record()})
    _edit_header(path, version_2)
    assert load_model(path)[1]["calibration"] == _calibration_record()
    _edit_header(path, lambda h: h.update(extra_sha256="0" * 64))  # a version 2 header has no such key
    refused(capsys, ["evaluate", path], "m.kcp: header.json: unknown key 'extra_sha256'")


def test_a_system_record_that_is_not_an_object(tmp_path, capsys, unicycle_bilinear):
    from kcpmpc.models import save_model
    path = tmp_path / "m.kcp"
    save_model(unicycle_bilinear, path, extra={"system": [1, 2]})
    refused(capsys, ["evaluate", path, "--system", "unicycle"], "m.kcp: the system record must be an object")


# -- outputs --------------------------------------------------------------------------------------
def test_an_output_that_is_an_input_is_refused(tmp_path, capsys, unicycle_bilinear):
    from kcpmpc.models import save_model
    data = tmp_path / "d.csv"
    data.write_text(HEADER + "0,0,0,0,0.1,0\n0,0.01,0,0,,\n")
    before = data.read_bytes()
    refused(capsys, ["train", "--data", data, "--out", data], "is also an input of this command")
    model = tmp_path / "m.kcp"
    save_model(unicycle_bilinear, model, extra={"system": Unicycle().describe()})
    link = tmp_path / "alias.kcp"
    link.symlink_to(model)
    refused(capsys, ["evaluate", model, "--json", link], "is also an input")
    s = scenario(tmp_path)
    refused(capsys, ["run", s, "--out", s], "is also an input")
    refused(capsys, ["calibrate", model, "--data", data, "--out", data], "is also an input")
    assert data.read_bytes() == before and s.stat().st_size > 0


def test_special_files_are_never_replaced(tmp_path, capsys):
    from kcpmpc.core import OutputError, atomic_write, check_writable
    fifo = tmp_path / "out.json"
    os.mkfifo(fifo)
    refused(capsys, ["run", scenario(tmp_path), "--out", fifo], "out.json: exists and is not a regular file")
    refused(capsys, ["run", scenario(tmp_path), "--out", "/dev/null", "--force"], "not a regular file")
    with pytest.raises(OutputError, match="not a regular file"):
        with atomic_write(fifo) as f:
            f.write("x")
    assert fifo.is_fifo()
    with pytest.raises(OutputError, match="not a regular file"):
        check_writable("/dev/null")


def test_symlinks_are_written_through_and_only_in_their_folder(tmp_path, capsys):
    from kcpmpc.core import atomic_write, check_writable, OutputError
    inside, outside = tmp_path / "out", tmp_path / "elsewhere"
    inside.mkdir()
    outside.mkdir()
    (outside / "victim.json").write_text("old")
    away = inside / "away.json"
    away.symlink_to(outside / "victim.json")
    refused(capsys, ["run", scenario(tmp_path), "--out", away], "symlink out of its folder")
    with pytest.raises(OutputError, match="symlink out of its folder"):
        check_writable(away)
    check_writable(away, force=True)
    (inside / "real.json").write_text("old")
    near = inside / "near.json"
    near.symlink_to("real.json")
    check_writable(near)
    with atomic_write(near) as f:
        f.write("new")
    assert near.is_symlink() and (inside / "real.json").read_text() == "new"
    assert (outside / "victim.json").read_text() == "old"


def test_no_setuid_bit_is_copied_and_long_names_fit(tmp_path):
    from kcpmpc.core import atomic_write
    target = tmp_path / "f.json"
    target.write_text("old")
    os.chmod(target, 0o6755)
    with atomic_write(target) as f:
        f.write("new")
    assert target.stat().st_mode & 0o7777 == 0o755
    long = tmp_path / ("x" * 235 + ".json")  # 240 bytes: a valid name
    with atomic_write(long) as f:
        f.write("{}")
    assert long.read_text() == "{}" and len(os.listdir(tmp_path)) == 2


# -- bounded work ---------------------------------------------------------------------------------
def test_dim_jobs_and_horizon_are_bounded_by_the_machine(tmp_path, capsys):
    refused(capsys, ["train", "--dim", "5000", "--out", tmp_path / "m.kcp"], "--dim: a lift of dimension 5000 "
            "needs about", "GiB available")
    refused(capsys, ["train", "--dim", "500000", "--out", tmp_path / "m.kcp"], "--dim: must be at most 100000")
    refused(capsys, ["run", "single_obstacle", "--jobs", "100000"], "--jobs", "per core")
    refused(capsys, ["calibrate", tmp_path / "m.kcp", "--data", "d.csv", "--horizon", "5000"],
            "--horizon: must be at most 1000")


def _worker_state():
    import signal
    import threading
    return (signal.getsignal(signal.SIGINT) is signal.SIG_IGN,
            any(t.name == "kcpmpc-parent-watch" for t in threading.enumerate()), os.getpid())


def test_local_workers_leave_ctrl_c_to_the_parent_and_watch_it():
    from kcpmpc.core import parallel_map
    results = parallel_map(_worker_state, [()] * 4, jobs=2, progress=False)
    assert all(ignored and watched for ignored, watched, _ in results)
    assert all(pid != os.getpid() for *_, pid in results)
    here = parallel_map(_worker_state, [()], jobs=1, progress=False)[0]  # in this process: untouched
    assert here[2] == os.getpid() and not here[1]


SLEEPERS = """
import os, sys, time
from kcpmpc.core import parallel_map
def nap(folder):
    open(os.path.join(folder, str(os.getpid())), "w").close()
    time.sleep(60)
try:
    parallel_map(nap, [(sys.argv[1],)] * 4, jobs=2, progress=False)
except KeyboardInterrupt:
    print("interrupted", file=sys.stderr)
"""


def _start_sleepers(tmp_path):
    import subprocess
    import sys
    import time
    proc = subprocess.Popen([sys.executable, "-c", SLEEPERS, str(tmp_path)], stderr=subprocess.PIPE,
                            text=True, start_new_session=True, env={**os.environ, "PYTHONPATH": os.getcwd()})
    deadline = time.monotonic() + 60
    while len(list(tmp_path.iterdir())) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    workers = [int(p.name) for p in tmp_path.iterdir()]
    assert len(workers) == 2
    return proc, workers


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie has ended
        return f.read().split(") ")[-1][0] != "Z"


@pytest.mark.slow
def test_ctrl_c_is_one_line_and_a_killed_parent_leaves_no_worker(tmp_path):
    import signal
    import time
    (tmp_path / "a").mkdir()
    proc, workers = _start_sleepers(tmp_path / "a")
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal does: the whole process group
    _, err = proc.communicate(timeout=60)
    assert "Traceback" not in err and "interrupted" in err, err
    (tmp_path / "b").mkdir()
    proc, workers = _start_sleepers(tmp_path / "b")
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 10
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(_alive(w) for w in workers)
