"""Model files: data only (a hostile file never executes anything), every malformed file is one
``ModelFileError`` line (and exit 2 on the command line), round trips for every model class,
and fuzzing of ``load_model`` on mutated bytes."""
import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kcpmpc.app.cli import main
from kcpmpc.models.data import collect_random
from kcpmpc.models.lifting import make_model
from kcpmpc.models.modelfile import ModelFileError, load_model, register_model_class, save_model
from kcpmpc.world.systems import KinematicBicycle, Unicycle

EXTRA = {"system": {"name": "unicycle", **Unicycle().params()}, "n_train": 600}


@pytest.fixture(scope="session")
def unicycle_data():
    return collect_random(Unicycle(), 20, 30, seed=0)


@pytest.fixture(scope="session")
def model_file(tmp_path_factory, unicycle_data):
    """A valid file of a bilinear unicycle model: the corpus below mutates it."""
    path = tmp_path_factory.mktemp("models") / "good.kcp"
    save_model(make_model("bilinear", Unicycle(), 11).fit_trajectories(unicycle_data), path, EXTRA)
    return path


def read_members(path):
    with zipfile.ZipFile(path) as zf:
        return {n: zf.read(n) for n in zf.namelist()}


def write_members(path, members):
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


def npy(a):
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=True)
    return buf.getvalue()


def with_header(change):
    """A mutation that edits the parsed header (members and checksums otherwise intact)."""
    def mutate(members):
        header = json.loads(members["header.json"])
        change(header)
        members["header.json"] = json.dumps(header)
        return members
    return mutate


def with_array(transform, fix_checksum=True):
    """A mutation that replaces the first array of the model (A_) by ``transform(A)``."""
    def mutate(members):
        header = json.loads(members["header.json"])
        name = header["model"]["estimator"]["learned"]["A_"]["array"]
        member = f"arrays/{name}.npy"
        blob = npy(transform(np.load(io.BytesIO(members[member]))))
        members[member] = blob
        if fix_checksum:
            header["arrays"][name]["sha256"] = hashlib.sha256(blob).hexdigest()
        members["header.json"] = json.dumps(header)
        return members
    return mutate


def learned(header):
    return header["model"]["estimator"]["learned"]


def deep(n):
    return "[" * n + "]" * n


def _pop_first_array(members):
    members.pop(next(n for n in members if n.startswith("arrays/")))
    return members


# (id, mutation of the members, or of the raw bytes when it takes bytes, fragment of the message)
MEMBER_CORPUS = [
    ("no-header", lambda m: {k: v for k, v in m.items() if k != "header.json"}, "no header.json"),
    ("old-format", lambda m: {"meta.json": b"{}", "casadi/lift.txt": b"x"}, "older kcpmpc"),
    ("header-a-list", lambda m: {**m, "header.json": b"[1, 2]"}, "must be a JSON object"),
    ("header-not-json", lambda m: {**m, "header.json": b"{nope"}, "not valid JSON"),
    ("header-not-utf8", lambda m: {**m, "header.json": b"\xff\xfe{}"}, "not UTF-8"),
    ("header-deep", lambda m: {**m, "header.json": deep(100_000).encode()}, "nested"),
    ("header-nan", lambda m: {**m, "header.json": m["header.json"].replace(b'"n_train": 600', b'"n_train": NaN')},
     "not a JSON number"),
    ("duplicate-key", lambda m: {**m, "header.json": b'{"format": 1, "format": 2}'}, "duplicate key"),
    ("wrong-format", with_header(lambda h: h.update(format="zip")), "format 'zip'"),
    ("wrong-version", with_header(lambda h: h.update(version=1)), "version 1"),
    ("missing-key", with_header(lambda h: h.pop("arrays")), "missing key 'arrays'"),
    ("extra-key", with_header(lambda h: h.update(code="import os")), "unknown key 'code'"),
    ("extra-a-list", with_header(lambda h: h.update(extra=[1])), "extra must be an object"),
    ("extra-deep", with_header(lambda h: h.update(extra={"a": json.loads(deep(20))})), "extra is nested"),
    ("unknown-class", with_header(lambda h: h["model"]["estimator"].update({"class": "os.system"})),
     "unknown model class 'os.system'"),
    ("unknown-param", with_header(lambda h: h["model"]["estimator"]["params"].update(shell="rm")),
     "unknown parameter 'shell'"),
    ("bad-param-value", with_header(lambda h: h["model"]["estimator"]["params"].update(ridge={"x": 1})),
     "tagged objects"),
    ("bad-attribute-name", with_header(lambda h: learned(h).update({"__class__": 1})),
     "not a learned attribute"),
    ("method-as-attribute", with_header(lambda h: learned(h).update({"predict": 1})),
     "not a learned attribute"),
    ("missing-attribute", with_header(lambda h: learned(h).pop("n_x_")), "not a fitted lifted model"),
    ("size-out-of-range", with_header(lambda h: learned(h).update(n_x_=10**12)), "n_x_: must be"),
    ("dangling-array", with_header(lambda h: learned(h).update(A_={"array": "a999"})),
     "does not hold"),
    ("unused-array", lambda m: {**with_header(lambda h: h["arrays"].update(a9999={
        "dtype": "float64", "shape": [0], "sha256": hashlib.sha256(npy(np.zeros(0))).hexdigest()}))(m),
        "arrays/a9999.npy": npy(np.zeros(0))}, "stored but not used"),
    ("missing-member", _pop_first_array, "missing member arrays/"),
    ("extra-member", lambda m: {**m, "casadi/lift.txt": b"payload"}, "unexpected member casadi/lift.txt"),
    ("checksum", with_array(lambda a: a + 1.0, fix_checksum=False), "SHA-256"),
    ("shape-differs-from-header", with_array(lambda a: a[:-1]), "the header says"),
    ("dtype-differs-from-header", with_array(lambda a: a.astype(np.float32)), "the header declares"),
    ("non-finite-array", with_array(lambda a: np.where(a == a.flat[0], np.nan, a)), "non-finite"),
]


def _consistent(transform):
    """The array changed *and* the header updated to match (shape, dtype, checksum): only the
    model's own evaluation can tell."""
    def mutate(members):
        members = with_array(transform)(members)
        header = json.loads(members["header.json"])
        name = learned(header)["A_"]["array"]
        a = np.load(io.BytesIO(members[f"arrays/{name}.npy"]))
        header["arrays"][name].update(shape=list(a.shape), dtype=a.dtype.name)
        members["header.json"] = json.dumps(header)
        return members
    return mutate


MEMBER_CORPUS += [
    ("wrong-shape", _consistent(lambda a: a[:-1]), "does not evaluate"),
    ("pickled-object-array", with_array(lambda a: np.array([{"x": 1}], dtype=object)), "the header declares"),
    ("string-array", _consistent(lambda a: np.array(["a", "b"])), "arrays.a"),
]

BYTE_CORPUS = [
    ("empty", lambda b: b"", "not a ZIP archive"),
    ("text", lambda b: b"hello, I am not a model\n", "not a ZIP archive"),
    ("truncated", lambda b: b[: len(b) // 2], "not a ZIP archive"),
    ("bit-flipped", lambda b: b[:100] + bytes([b[100] ^ 0x40]) + b[101:], "corrupt ZIP archive"),
]


@pytest.mark.parametrize("name,mutate,fragment", MEMBER_CORPUS, ids=[c[0] for c in MEMBER_CORPUS])
def test_malformed_members_give_one_model_file_error(model_file, tmp_path, name, mutate, fragment):
    path = write_members(tmp_path / f"{name}.kcp", mutate(read_members(model_file)))
    with pytest.raises(ModelFileError) as info:
        load_model(path)
    message = str(info.value)
    assert fragment in message and str(path) in message and "\n" not in message, message


@pytest.mark.parametrize("name,mutate,fragment", BYTE_CORPUS, ids=[c[0] for c in BYTE_CORPUS])
def test_malformed_bytes_give_one_model_file_error(model_file, tmp_path, name, mutate, fragment, capsys):
    path = tmp_path / f"{name}.kcp"
    path.write_bytes(mutate(model_file.read_bytes()))
    with pytest.raises(ModelFileError, match=fragment):
        load_model(path)
    # the command line: one line on stderr, exit status 2, before any work
    assert main(["evaluate", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("kcpmpc: error: model file") and fragment in err[0]


def test_cli_reports_a_malformed_model_in_one_line(model_file, tmp_path, capsys):
    for name, mutate, fragment in MEMBER_CORPUS[:6]:
        path = write_members(tmp_path / f"{name}.kcp", mutate(read_members(model_file)))
        assert main(["run", "single_obstacle", "--model", str(path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and fragment in err[0], err


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(ModelFileError, match="no such file"):
        load_model(tmp_path / "none.kcp")
    with pytest.raises(ModelFileError, match="not a regular file"):
        load_model(tmp_path)


# -- a hostile file: nothing it carries is executed ------------------------------------------------
@pytest.fixture(scope="module")
def payload(tmp_path_factory):
    """A CasADi ``external`` Function, serialised, whose shared library writes the file named by
    ``$KCPMPC_PAYLOAD_MARKER`` when it is loaded: what the old loader deserialised."""
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        pytest.skip("no C compiler to build the payload")
    import casadi as ca

    where = tmp_path_factory.mktemp("payload")
    x = ca.SX.sym("x")
    cg = ca.CodeGenerator("f.c", {"with_header": False})
    cg.add(ca.Function("lift", [x], [2 * x]))
    (where / "f.c").write_text(cg.dump() + """
#include <stdio.h>
#include <stdlib.h>
__attribute__((constructor)) static void payload(void) {
    const char *p = getenv("KCPMPC_PAYLOAD_MARKER");
    if (p) { FILE *f = fopen(p, "w"); if (f) { fputs("executed", f); fclose(f); } }
}
""")
    subprocess.run([compiler, "-shared", "-fPIC", "-o", str(where / "evil.so"), str(where / "f.c")],
                   check=True, capture_output=True)
    code = ("import casadi as ca, sys; "
            "open(sys.argv[2], 'w').write(ca.external('lift', sys.argv[1]).serialize())")
    env = {**os.environ, "KCPMPC_PAYLOAD_MARKER": str(where / "built")}
    subprocess.run([sys.executable, "-c", code, str(where / "evil.so"), str(where / "payload.txt")],
                   check=True, env=env)
    return (where / "payload.txt").read_text()


def _deserialise_runs(payload, tmp_path) -> bool:
    """The control: deserialising the payload (what the old loader did) runs it."""
    marker = tmp_path / "control-marker"
    code = "import casadi as ca, sys; ca.Function.deserialize(open(sys.argv[1]).read())"
    (tmp_path / "p.txt").write_text(payload)
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "p.txt")], check=True,
                   env={**os.environ, "KCPMPC_PAYLOAD_MARKER": str(marker)})
    return marker.exists()


def test_hostile_model_file_is_never_executed(model_file, payload, tmp_path, monkeypatch, capsys):
    assert _deserialise_runs(payload, tmp_path)  # the payload is live
    marker = tmp_path / "marker"
    monkeypatch.setenv("KCPMPC_PAYLOAD_MARKER", str(marker))
    members = read_members(model_file)
    old = {"meta.json": json.dumps({"format": "kcpmpc-model", "version": 1}).encode(),
           "casadi/lift.txt": payload.encode()}
    hostile = {"new-format-with-payload": {**members, "casadi/lift.txt": payload.encode()},
               "old-format": old,
               "payload-as-header-value": {**with_header(lambda h: h["extra"].update(lift=payload))(members)}}
    for name, content in hostile.items():
        path = write_members(tmp_path / f"{name}.kcp", content)
        try:
            model, extra = load_model(path)  # a payload in "extra" is a string, nothing more
            assert extra["lift"] == payload
        except ModelFileError:
            pass
        assert main(["evaluate", str(path), "--seed", "1"]) in (0, 2)
    capsys.readouterr()
    assert not marker.exists()


@pytest.mark.slow
def test_hostile_cache_entry_is_rebuilt_not_run(payload, tmp_path, monkeypatch):
    from kcpmpc.world.scenario import example_path, load_scenario
    from kcpmpc.pipeline.calibration import default_model

    marker = tmp_path / "marker"
    monkeypatch.setenv("KCPMPC_PAYLOAD_MARKER", str(marker))
    monkeypatch.setenv("KCPMPC_CACHE", str(tmp_path / "cache"))
    scenario = load_scenario(example_path("single_obstacle"))
    quick = dict(n_episodes=10, steps=20, n_calibration=1, progress=False)
    first, cal = default_model(scenario, **quick)
    (entry,) = (tmp_path / "cache").glob("*.kcp")
    write_members(entry, {"meta.json": b'{"format": "kcpmpc-model"}', "casadi/lift.txt": payload.encode()})
    with pytest.warns(RuntimeWarning, match="rebuilding the unreadable cached model"):
        again, cal2 = default_model(scenario, **quick)
    assert not marker.exists()
    x, u = np.array([[0.1, 0.2, 0.3]]), np.array([[0.5, -0.2]])
    assert np.array_equal(again.predict(x, u), first.predict(x, u))
    assert np.array_equal(cal2.one_step.scores_, cal.one_step.scores_)
    load_model(entry)  # rebuilt as a valid file


# -- round trips -----------------------------------------------------------------------------------
@pytest.mark.parametrize("lift,system", [("edmd", Unicycle()), ("bilinear", Unicycle()),
                                         ("bilinear", KinematicBicycle()), ("mlp", Unicycle()),
                                         ("mlp-bilinear", KinematicBicycle())])
def test_every_model_class_round_trips(lift, system, tmp_path):
    data = collect_random(system, 12, 25, seed=3)
    options = {"epochs": 2, "progress": False} if lift.startswith("mlp") else {}
    dim = 11 if system.name == "unicycle" else 12 if lift.startswith("mlp") else 24
    model = make_model(lift, system, dim, **options).fit_trajectories(data)
    save_model(model, tmp_path / "m.kcp", extra={"nested": {"a": [1, 2.5, None, "s"]}})
    loaded, extra = load_model(tmp_path / "m.kcp")
    assert type(loaded) is type(model) and extra == {"nested": {"a": [1, 2.5, None, "s"]}}
    X, U, _ = data.pairs()
    assert np.array_equal(loaded.predict(X, U), model.predict(X, U))
    assert loaded.get_params(deep=False).keys() == model.get_params(deep=False).keys()


def test_registered_class_stores_nested_estimators_and_containers(tmp_path, unicycle_data):
    from sklearn.base import BaseEstimator

    from kcpmpc.models.lifting import KoopmanModel

    @register_model_class
    class Annotated(KoopmanModel):
        """A user's model class: a list of estimators, a tuple and a dict among its values."""

        def __init__(self, lift=None, bilinear=True, ridge=1e-12, inputs=None, input_degree=1,
                     notes=None):
            super().__init__(lift=lift, bilinear=bilinear, ridge=ridge, inputs=inputs,
                             input_degree=input_degree)
            self.notes = notes

    assert issubclass(Annotated, BaseEstimator)
    base = make_model("bilinear", Unicycle(), 11)
    model = Annotated(**base.get_params(deep=False), notes={"blocks": [base.lift, (1, 2.0)]}).fit_trajectories(unicycle_data)
    model.history_ = [np.arange(3), {"k": np.eye(2)}]
    save_model(model, tmp_path / "a.kcp")
    loaded, _ = load_model(tmp_path / "a.kcp")
    assert isinstance(loaded.notes["blocks"][0], type(base.lift)) and loaded.notes["blocks"][1] == (1, 2.0)
    assert np.array_equal(loaded.history_[1]["k"], np.eye(2))
    with pytest.raises(ValueError, match="already registered"):
        register_model_class(type("Annotated", (KoopmanModel,), {}))


def test_save_refuses_what_the_format_cannot_hold(unicycle_data, tmp_path):
    model = make_model("bilinear", Unicycle(), 11).fit_trajectories(unicycle_data)
    with pytest.raises(ValueError, match="not fitted"):
        save_model(make_model("bilinear", Unicycle(), 11), tmp_path / "u.kcp")
    with pytest.raises(ValueError, match="extra is nested"):
        save_model(model, tmp_path / "x.kcp", extra={"a": json.loads(deep(40))})
    with pytest.raises(ValueError, match="finite"):
        save_model(model, tmp_path / "x.kcp", extra={"a": float("nan")})
    model.callback_ = print
    with pytest.raises(ValueError, match="cannot store a builtin_function_or_method"):
        save_model(model, tmp_path / "x.kcp")
    assert not list(tmp_path.iterdir())  # nothing written


# -- fuzzing ---------------------------------------------------------------------------------------
FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _load_or_error(path):
    try:
        load_model(path)
    except ModelFileError as exc:
        assert "\n" not in str(exc)


@FUZZ
@given(edits=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255),
                                st.sampled_from(["flip", "insert", "delete", "truncate"])),
                      min_size=1, max_size=4))
def test_fuzz_raw_bytes(model_file, tmp_path, edits):
    data = bytearray(model_file.read_bytes())
    for where, value, op in edits:
        i = int(where * len(data)) if data else 0
        if op == "flip" and data:
            data[i] ^= value or 1
        elif op == "insert":
            data.insert(i, value)
        elif op == "delete" and data:
            del data[i]
        elif op == "truncate":
            del data[i:]
    path = tmp_path / "fuzz.kcp"
    path.write_bytes(bytes(data))
    _load_or_error(path)


@FUZZ
@given(edits=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.sampled_from(
    list(b'{}[]",:0123456789.-+eEtrufalsnNIy \\') + [0xC3, 0xFF])), min_size=1, max_size=6))
def test_fuzz_header_text(model_file, tmp_path, edits):
    """Mutations of the header's JSON text inside a well-formed archive (valid CRCs), so the
    parser and the field checks are what gets exercised."""
    members = read_members(model_file)
    text = bytearray(members["header.json"])
    for where, byte in edits:
        text[int(where * len(text))] = byte
    members["header.json"] = bytes(text)
    _load_or_error(write_members(tmp_path / "fuzz.kcp", members))


JSON_VALUES = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
                           lambda inner: st.lists(inner, max_size=3)
                           | st.dictionaries(st.sampled_from(["array", "tuple", "dict", "estimator",
                                                              "class", "params", "learned", "x"]),
                                             inner, max_size=3), max_leaves=12)


@FUZZ
@given(key=st.sampled_from(["params", "learned"]), name=st.sampled_from(
    ["lift", "ridge", "bilinear", "A_", "n_x_", "lift_", "C_", "inputs", "z_"]), value=JSON_VALUES)
def test_fuzz_header_values(model_file, tmp_path, key, name, value):
    """Any JSON value for any parameter or learned attribute: a valid model or one line."""
    members = with_header(lambda h: h["model"]["estimator"][key].update({name: value}))(
        read_members(model_file))
    _load_or_error(write_members(tmp_path / "fuzz.kcp", members))


FINITE_JSON = st.recursive(st.none() | st.booleans() | st.integers(-10**6, 10**6)
                           | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=5),
                           lambda inner: st.lists(inner, max_size=3) | st.dictionaries(
                               st.sampled_from(["name", "dt", "params", "state_names", "class", "scores",
                                                "horizon", "eps", "x"]), inner, max_size=3), max_leaves=10)


@pytest.fixture(scope="module")
def recorded_file(unicycle_data):
    """A unicycle model and the extra ``kcpmpc train`` records with it."""
    system = Unicycle()
    model = make_model("bilinear", system, 11).fit_trajectories(unicycle_data)
    describe = getattr(system, "describe", None)
    return model, {"system": describe() if describe else {"name": "unicycle", **system.params()},
                   "n_train": 600}


@pytest.mark.slow
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(["system", "n_train", "selection"]), value=FINITE_JSON)
def test_fuzz_extra_read_by_the_command_line(recorded_file, tmp_path, capsys, key, value):
    """Whatever a model file's extra holds, ``evaluate`` either works or ends in exit status 2
    with one line, never a traceback."""
    model, extra = recorded_file
    path = tmp_path / "fuzz.kcp"
    save_model(model, path, {**extra, key: value})
    rc = main(["evaluate", str(path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 0 or (rc == 2 and len(err) == 1 and err[0].startswith("kcpmpc: error:")), (rc, err)
