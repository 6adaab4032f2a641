"""Fuzzed hostile files, per kind (``tests/hostile_files.py``): every reader returns or raises one
``ValueError`` line. The fast tier runs a few examples per kind with a fixed seed
(``derandomize``); ``benchmarks/fuzz.py`` runs 10,000 per kind and records the count and seed."""
import pytest
from hypothesis import HealthCheck, given, settings

import hostile_files as H

FAST = settings(max_examples=40, derandomize=True, deadline=None, database=None,
                suppress_health_check=list(HealthCheck))


@pytest.fixture(scope="module")
def model_bytes(tmp_path_factory, unicycle_bilinear):
    from kcpmpc.models import save_model
    from kcpmpc.world.systems import Unicycle
    path = tmp_path_factory.mktemp("fuzz") / "m.kcp"
    save_model(unicycle_bilinear, path, extra={"system": Unicycle().describe()})
    return path.read_bytes()


@pytest.mark.parametrize("kind", ["scenario", "csv", "npz", "calibration", "map", "mapimage"])
def test_fuzzed_files_are_one_line_or_read(kind, tmp_path_factory):
    folder = tmp_path_factory.mktemp(kind)

    @FAST
    @given(H.strategy(kind))
    def check(data):
        H.holds(kind, data, folder)

    check()


@pytest.mark.parametrize("kind", ["world", "model"])
def test_fuzzed_worlds_and_models_are_one_line_or_read(kind, tmp_path_factory, model_bytes):
    pytest.importorskip("irsim")
    folder = tmp_path_factory.mktemp(kind)

    @settings(FAST, max_examples=15)
    @given(H.strategy(kind, model_bytes))
    def check(data):
        H.holds(kind, data, folder)

    check()


def test_fuzzed_bags_are_one_line_or_read(tmp_path_factory):
    """A hundred hostile ROS 2 bags (``hostile_files.bag_files``: SQLite3 and MCAP bags written
    by rosbags with wrong types, missing topics, timestamps out of order or at the int64 limit,
    then truncated, flipped, given huge integer fields or an edited metadata.yaml) with a fixed
    seed: each is read or refused in one line; ``benchmarks/fuzz.py --kinds bag`` runs 10,000."""
    pytest.importorskip("rosbags")
    folder = tmp_path_factory.mktemp("bag")

    @settings(FAST, max_examples=100)
    @given(H.strategy("bag"))
    def check(data):
        H.holds("bag", data, folder)

    check()
