"""ROS bags as recorded data (kcpmpc.models.bags): bags written by rosbags' own writers train the
same model as the same data in CSV; every bad bag is one line."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rosbags")
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from kcpmpc.app.cli import main  # noqa: E402
from kcpmpc.models import DataFileError, Trajectories, collect_random, fit_model  # noqa: E402
from kcpmpc.models.bags import BAG_GAP_STEPS, align, quaternion_yaw, read_recorded  # noqa: E402
from kcpmpc.world import make_system  # noqa: E402

DT_NS = 100_000_000          # the unicycle's dt, 0.1 s
EPISODE_GAP_NS = 2 * 10**9   # between episodes: more than BAG_GAP_STEPS periods


@pytest.fixture(scope="module")
def system():
    return make_system("unicycle")


@pytest.fixture(scope="module")
def data(system):
    """Random-excitation episodes with the heading wrapped to (-pi, pi] (as a quaternion's yaw)."""
    d = collect_random(system, n_episodes=4, steps=25, seed=3)
    for x in d.states:
        x[:, 2] = np.angle(np.exp(1j * x[:, 2]))
    return d


def _messages(data):
    """Odometry at twice the control rate (the grid times and, linearly interpolated, the
    midpoints) and commands at their own times (each sent 30 ms and again 10 ms before the grid
    time it is held at): [(topic, t_ns, fields)]."""
    out = []
    t0 = 10**9
    for x, u in zip(data.states, data.inputs):
        theta = np.unwrap(x[:, 2])
        for k in range(len(x)):
            t = t0 + k * DT_NS
            out.append(("/odom", t, (x[k, 0], x[k, 1], x[k, 2])))
            if k + 1 < len(x):
                mid = 0.5 * (x[k] + x[k + 1])
                out.append(("/odom", t + DT_NS // 2, (mid[0], mid[1], 0.5 * (theta[k] + theta[k + 1]))))
        for k in range(len(u)):
            t = t0 + k * DT_NS
            out.append(("/cmd_vel", t - 30_000_000, tuple(u[k])))
            out.append(("/cmd_vel", t - 10_000_000, tuple(u[k])))
        t0 += len(x) * DT_NS + EPISODE_GAP_NS
    return sorted(out, key=lambda m: m[1])


def _odometry(ts, t, x, y, yaw, scale=1.0):
    T = ts.types
    stamp = T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)
    Header = T["std_msgs/msg/Header"]
    header = Header(stamp=stamp, frame_id="odom", **({"seq": 0} if "seq" in Header.__dataclass_fields__ else {}))
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=float(scale * np.sin(yaw / 2)),
                                                      w=float(scale * np.cos(yaw / 2))))
    v3 = T["geometry_msgs/msg/Vector3"]
    twist = T["geometry_msgs/msg/Twist"](linear=v3(x=0.0, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=0.0))
    return T["nav_msgs/msg/Odometry"](
        header=header, child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))


def _twist(ts, v, omega):
    v3 = ts.types["geometry_msgs/msg/Vector3"]
    return ts.types["geometry_msgs/msg/Twist"](linear=v3(x=float(v), y=0.0, z=0.0),
                                               angular=v3(x=0.0, y=0.0, z=float(omega)))


TYPES = {"/odom": "nav_msgs/msg/Odometry", "/cmd_vel": "geometry_msgs/msg/Twist"}


def write_bag(path, messages, storage="mcap", types=None):
    """A ROS 2 bag (rosbags' writer; ``storage`` mcap or sqlite3) or, for a ``.bag`` path, a
    ROS 1 bag of ``messages``."""
    types = types or TYPES
    ros1 = str(path).endswith(".bag")
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    writer = Writer1(path) if ros1 else Writer(path, version=9, storage_plugin=(
        StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3))
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    with writer:
        conns = {topic: writer.add_connection(topic, msgtype, typestore=ts) for topic, msgtype in types.items()}
        for topic, t, fields in messages:
            msgtype = types[topic]
            if msgtype == "nav_msgs/msg/Odometry":
                msg = _odometry(ts, t, *fields)
            elif msgtype == "geometry_msgs/msg/Twist":
                msg = _twist(ts, *fields)
            else:
                msg = ts.types[msgtype](data="x")
            writer.write(conns[topic], t, serialize(msg, msgtype))
    return path


@pytest.mark.parametrize("kind", ["mcap", "sqlite3", "ros1"])
def test_bag_trains_the_model_of_the_same_data_in_csv(tmp_path, system, data, kind):
    bag = write_bag(tmp_path / ("run.bag" if kind == "ros1" else "run"), _messages(data), kind)
    from_bag = read_recorded(bag, system, state_topic="/odom", input_topic="/cmd_vel")
    csv = tmp_path / "run.csv"
    data.save(csv, system)
    from_csv = Trajectories.load(csv, system)
    assert from_bag.n_episodes == from_csv.n_episodes == 4
    for a, b in zip(from_bag.states, from_csv.states):
        np.testing.assert_allclose(a, b, atol=1e-12)
    m_bag, _ = fit_model("bilinear", system, from_bag, 11, seed=0)
    m_csv, _ = fit_model("bilinear", system, from_csv, 11, seed=0)
    for name in ("A_", "B_", "H_"):
        np.testing.assert_allclose(getattr(m_bag, name), getattr(m_csv, name), atol=1e-9, rtol=0)


def test_a_bag_file_names_its_folder_and_the_cli_trains_on_it(tmp_path, system, data):
    folder = write_bag(tmp_path / "run", _messages(data), "mcap")
    storage = next(folder.glob("*.mcap"))
    out = tmp_path / "m.kcp"
    assert main(["train", "--data", str(storage), "--state-topic", "/odom", "--input-topic", "/cmd_vel",
                 "--out", str(out)]) == 0
    assert out.exists()


def _error(capsys, argv) -> str:
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def test_bad_bags_are_one_line(tmp_path, capsys, data):
    good = _messages(data)
    missing = write_bag(tmp_path / "missing", [m for m in good if m[0] == "/odom"], types={"/odom": TYPES["/odom"]})
    wrong = write_bag(tmp_path / "wrong", [("/cmd_vel", 10**9, ())] + [m for m in good if m[0] == "/odom"],
                      types={"/odom": TYPES["/odom"], "/cmd_vel": "std_msgs/msg/String"})
    late = [(topic, t + (10**12 if topic == "/cmd_vel" else 0), f) for topic, t, f in good]
    apart = write_bag(tmp_path / "apart", late)
    train = ["train", "--state-topic", "/odom", "--input-topic", "/cmd_vel", "--out", str(tmp_path / "m.kcp")]
    line = _error(capsys, [*train, "--data", str(missing)])
    assert "no topic '/cmd_vel'" in line and "/odom" in line and str(missing) in line
    line = _error(capsys, [*train, "--data", str(wrong)])
    assert "std_msgs/msg/String" in line and "/cmd_vel" in line
    line = _error(capsys, [*train, "--data", str(apart)])
    assert "no overlap in time" in line
    line = _error(capsys, ["train", "--data", str(apart), "--out", str(tmp_path / "m.kcp")])
    assert "--state-topic" in line
    bare = tmp_path / "bare.mcap"
    bare.write_bytes(b"\x89MCAP0\r\n")
    line = _error(capsys, [*train, "--data", str(bare)])
    assert "metadata.yaml" in line


def test_alignment_holds_the_command_and_splits_at_gaps():
    """Zero-order hold on the command (the last one at or before each grid time) and linear
    interpolation of the states, checked by hand; a silent odometry splits the episode."""
    s = 10**9
    state_t = np.array([0, 50, 100, 150, 200, 800, 900, 1000]) * 10**6 + s
    states = np.arange(len(state_t), dtype=float)[:, None] * np.array([[1.0, 2.0]])
    input_t = np.array([-5, 60, 120, 790, 880]) * 10**6 + s
    inputs = np.array([[1.0], [2.0], [3.0], [4.0], [5.0]])
    d = align(state_t, states, input_t, inputs, 0.1)
    assert d.n_episodes == 2   # 200 ms -> 800 ms is more than BAG_GAP_STEPS periods? no: 600 > 500
    assert BAG_GAP_STEPS * 100 < 600
    np.testing.assert_allclose(d.states[0][:, 0], [0, 2, 4])       # t = 0, 100, 200 ms
    np.testing.assert_allclose(d.inputs[0][:, 0], [1, 2])          # held from -5 and 60 ms
    np.testing.assert_allclose(d.states[1][:, 0], [5, 6, 7])       # t = 800, 900, 1000 ms
    np.testing.assert_allclose(d.inputs[1][:, 0], [4, 5])
    with pytest.raises(DataFileError, match="no overlap in time"):
        align(state_t, states, input_t + 10**12, inputs, 0.1)


def test_quaternion_yaw_matches_scipy():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    q = Rotation.random(50, random_state=rng).as_quat()   # x, y, z, w
    np.testing.assert_allclose(quaternion_yaw(*q.T), Rotation.from_quat(q).as_euler("ZYX")[:, 0], atol=1e-12)


def test_orientations_are_normalised_and_the_zero_quaternion_is_refused(tmp_path, system, data):
    """A quaternion of any non-zero scale (even near the float limits) stands for the same rotation,
    so the yaw read from a bag does not depend on it; a zero quaternion is no rotation: refused,
    naming the message and the field."""
    good = [m for m in _messages(data) if m[1] < 10**9 + 25 * DT_NS]   # the first episode
    topics = {"state_topic": "/odom", "input_topic": "/cmd_vel"}
    unit = read_recorded(write_bag(tmp_path / "unit", good), system, **topics)
    scaled = [(topic, t, (*f, 1e-300 if k % 2 else 1e300) if topic == "/odom" else f)
              for k, (topic, t, f) in enumerate(good)]
    got = read_recorded(write_bag(tmp_path / "scaled", scaled), system, **topics)
    np.testing.assert_allclose(got.states[0], unit.states[0], atol=1e-12)
    odom = [i for i, m in enumerate(good) if m[0] == "/odom"]
    topic, t, f = good[odom[7]]
    zero = [*good[:odom[7]], (topic, t, (*f, 0.0)), *good[odom[7] + 1:]]
    with pytest.raises(DataFileError, match=r"/odom\.orientation: message 7: the orientation is the zero quaternion"):
        read_recorded(write_bag(tmp_path / "zero", zero), system, **topics)
