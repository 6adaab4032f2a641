"""Recorded data files: CSV and .npz round trips, files written by hand, and bad files (one line
naming the line or row and the column)."""
import csv

import numpy as np
import pytest

from kcpmpc.models.data import DataFileError, Trajectories, collect_random
from kcpmpc.world.systems import KinematicBicycle, Unicycle

SYSTEM = Unicycle(dt=0.1)
HEADER = "episode,x,y,theta,v,omega\n"


@pytest.fixture(scope="module")
def data():
    return collect_random(SYSTEM, 4, 7, seed=2, process_std=[0.01, 0.01, 0.0])


def same(a: Trajectories, b: Trajectories) -> bool:
    return (a.n_episodes == b.n_episodes
            and all(np.array_equal(x, y) for x, y in zip(a.states, b.states))
            and all(np.array_equal(x, y) for x, y in zip(a.inputs, b.inputs)))


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_round_trip_is_exact(tmp_path, data, suffix):
    path = tmp_path / f"d{suffix}"
    data.save(path, SYSTEM)
    assert same(Trajectories.load(path, SYSTEM), data)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary left behind


def test_csv_layout_is_one_row_per_step_with_an_empty_last_input(tmp_path, data):
    path = tmp_path / "d.csv"
    data.save(path, SYSTEM)
    rows = list(csv.reader(path.open()))
    assert rows[0] == ["episode", "x", "y", "theta", "v", "omega"]
    assert len(rows) == 1 + data.n_episodes * 8
    assert rows[8][0] == "0" and rows[8][4:] == ["", ""] and rows[9][0] == "1"
    assert float(rows[1][4]) == data.inputs[0][0, 0]


def test_a_csv_written_by_hand_in_another_column_order_loads(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("omega,v,episode,theta,y,x\n"
                    "0.5,1.0,7,0,0,0\n"
                    ",,7,0.05,0,0.1\n"
                    "\n"
                    "0,0.5,3,0,1,1\n"
                    "0,0.5,3,0,1,1.05\n"
                    ",,3,0,1,1.1\n")
    d = Trajectories.load(path, SYSTEM)
    assert d.n_episodes == 2 and d.n_samples == 3
    assert np.allclose(d.states[0], [[0, 0, 0], [0.1, 0, 0.05]])
    assert np.allclose(d.inputs[0], [[1.0, 0.5]])
    assert np.allclose(d.states[1][:, 0], [1.0, 1.05, 1.1])


@pytest.mark.parametrize("body, message", [
    ("", "empty file: needs a header line episode,x,y,theta,v,omega"),
    ("episode,x,y,theta,v\n", "missing column 'omega'"),
    ("episode,x,y,x,theta,v,omega\n", "column 'x' appears twice"),
    (HEADER, "no data rows after the header"),
    (HEADER + "0,0,0,0,1,0\n0,0.1,0,0,,\n0,1,2,3,4\n", "line 4: 5 values, the header has 6 columns"),
    (HEADER + "0,0,0,0,1,0\n0.5,0.1,0,0,,\n", "line 3, column 'episode': must be an integer, got '0.5'"),
    (HEADER + "0,0,abc,0,1,0\n0,0.1,0,0,,\n", "line 2, column 'y': must be a finite number, got 'abc'"),
    (HEADER + "0,0,0,0,1,0\n0,0.1,nan,0,,\n", "line 3, column 'y': must be a finite number, got 'nan'"),
    (HEADER + "0,0,0,0,1,inf\n0,0.1,0,0,,\n", "line 2, column 'omega': must be a finite number"),
    (HEADER + "0,,0,0,1,0\n0,0.1,0,0,,\n", "line 2, column 'x': must be a finite number, got ''"),
    (HEADER + "0,0,0,0,1,\n0,0.1,0,0,1,0\n0,0.2,0,0,,\n",
     "line 2, column 'omega': empty, but only the last row of episode 0 may have no input"),
    (HEADER + "0,0,0,0,1,0\n0,0.1,0,0,1,0\n", "line 3: the last row of episode 0 has an input"),
    (HEADER + "0,0,0,0,1,0\n0,0.1,0,0,,\n1,0,0,0,,\n", "line 4: episode 1 has a single row"),
    (HEADER + "0,0,0,0,1,0\n0,0.1,0,0,,\n1,0,0,0,1,0\n1,0,0,0,,\n0,0,0,0,1,0\n0,0,0,0,,\n",
     "line 6: episode 0 appears again after other episodes"),
])
def test_a_bad_csv_is_one_line_naming_the_line_and_column(tmp_path, body, message):
    path = tmp_path / "bad.csv"
    path.write_text(body)
    with pytest.raises(DataFileError) as info:
        Trajectories.load(path, SYSTEM)
    text = str(info.value)
    assert text.startswith(str(path)) and message in text and "\n" not in text


def test_a_file_of_another_system_names_the_column(tmp_path, data):
    path = tmp_path / "d.csv"
    data.save(path, SYSTEM)
    with pytest.raises(DataFileError, match="missing column 'speed'"):
        Trajectories.load(path, KinematicBicycle())
    data.save(tmp_path / "d.npz", SYSTEM)
    with pytest.raises(DataFileError, match=r"state_names are \['x', 'y', 'theta'\], bicycle has"):
        Trajectories.load(tmp_path / "d.npz", KinematicBicycle())


def _npz(path, **changes):
    arrays = {"episode": np.array([0, 0, 0]), "states": np.zeros((3, 3)),
              "inputs": np.array([[1.0, 0.0], [1.0, 0.0], [np.nan, np.nan]]),
              "state_names": np.array(["x", "y", "theta"]), "input_names": np.array(["v", "omega"])}
    arrays.update(changes)
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})


@pytest.mark.parametrize("changes, message", [
    ({"inputs": None}, "missing array 'inputs'"),
    ({"states": np.zeros((3, 2))}, "'states' must be a float array of shape (3, 3)"),
    ({"episode": np.array([0.0, 0.0, 0.0])}, "'episode' must be a 1-d integer array"),
    ({"states": np.array([[0, 0, 0], [0, np.nan, 0], [0, 0, 0]], float)},
     "row 1, column 'y': must be a finite number"),
    ({"inputs": np.array([[1.0, 0.0], [np.nan, 0.0], [np.nan, np.nan]])},
     "row 1, column 'v': empty, but only the last row of episode 0 may have no input"),
    ({"input_names": np.array(["speed", "omega"])}, "input_names are ['speed', 'omega']"),
])
def test_a_bad_npz_is_one_line_naming_the_row_and_column(tmp_path, changes, message):
    path = tmp_path / "bad.npz"
    _npz(path, **changes)
    with pytest.raises(DataFileError) as info:
        Trajectories.load(path, SYSTEM)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_an_npz_needing_pickle_or_not_a_zip_is_refused(tmp_path):
    path = tmp_path / "obj.npz"
    np.savez(path, episode=np.array([0, 0]), states=np.array([{"a": 1}, 2], dtype=object),
             inputs=np.zeros((2, 2)), state_names=np.array(["x", "y", "theta"]),
             input_names=np.array(["v", "omega"]))
    with pytest.raises(DataFileError, match="member states: dtype object is not a plain number"):
        Trajectories.load(path, SYSTEM)
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(DataFileError, match="not a readable .npz file"):
        Trajectories.load(tmp_path / "text.npz", SYSTEM)
    with pytest.raises(DataFileError, match="no such file"):
        Trajectories.load(tmp_path / "missing.csv", SYSTEM)
    with pytest.raises(ValueError, match="recorded data are .csv or .npz files"):
        Trajectories.load(tmp_path / "d.json", SYSTEM)


# -- --columns: which column holds which state, input, time, episode -----------------------------
def test_columns_name_the_files_own_columns(tmp_path, data):
    """A log with its own names and a time column called 'stamp' reads as the system's data;
    the time column splits at a gap."""
    path = tmp_path / "log.csv"
    names = {"x": "pos_x", "y": "pos_y", "theta": "yaw", "v": "cmd_v", "omega": "cmd_w"}
    rows = ["run,pos_x,pos_y,yaw,cmd_v,cmd_w,stamp,x"]
    for e, (x, u) in enumerate(zip(data.states, data.inputs)):
        for k, state in enumerate(x):
            cmd = ["", ""] if k == len(u) else [repr(float(v)) for v in u[k]]
            rows.append(",".join([str(e), *map(repr, map(float, state)), *cmd, repr(0.1 * k), "9"]))
    path.write_text("\n".join(rows) + "\n")
    with pytest.warns(UserWarning, match="ignoring the column 'x'"):
        d = Trajectories.load(path, SYSTEM, columns={**names, "time": "stamp", "episode": "run"})
    assert same(d, data)


def test_columns_rename_and_reorder_npz_names(tmp_path, data):
    path = tmp_path / "d.npz"
    data.save(path, SYSTEM)
    with np.load(path) as saved:
        episode, X, U = saved["episode"], saved["states"], saved["inputs"]
    np.savez(path, episode=episode, states=X[:, [2, 0, 1]], inputs=U[:, ::-1],
             state_names=np.array(["yaw", "px", "py"]), input_names=np.array(["omega", "v"]))
    d = Trajectories.load(path, SYSTEM, columns={"x": "px", "y": "py", "theta": "yaw"})
    assert same(d, data)
    with pytest.raises(DataFileError, match="state_names"):
        Trajectories.load(path, SYSTEM)


@pytest.mark.parametrize("columns, message", [
    ({"speed": "v"}, "unknown role 'speed'"),
    ({"x": "a", "y": "a"}, "column 'a' is given to two roles"),
    ({"x": "pos_x"}, "missing column 'pos_x' (--columns x=pos_x)"),
])
def test_bad_columns_are_one_line(tmp_path, data, columns, message):
    path = tmp_path / "d.csv"
    data.save(path, SYSTEM)
    with pytest.raises(ValueError) as err:
        Trajectories.load(path, SYSTEM, columns=columns)
    assert message in str(err.value) and "\n" not in str(err.value)
