import os

import matplotlib
import pytest

matplotlib.use("Agg")


@pytest.fixture(scope="session", autouse=True)
def model_cache(tmp_path_factory):
    """Models trained by the tests are cached once per session, never outside it."""
    path = tmp_path_factory.mktemp("kcpmpc-cache")
    old = os.environ.get("KCPMPC_CACHE")
    os.environ["KCPMPC_CACHE"] = str(path)
    yield path
    if old is None:
        os.environ.pop("KCPMPC_CACHE", None)
    else:
        os.environ["KCPMPC_CACHE"] = old


@pytest.fixture(scope="session")
def unicycle():
    from kcpmpc.systems import Unicycle
    return Unicycle()


@pytest.fixture(scope="session")
def unicycle_bilinear(unicycle):
    """A bilinear model (p = 11) of the unicycle from 60 random episodes of 40 steps."""
    from kcpmpc.data import collect_random
    from kcpmpc.lifting import make_model
    return make_model("bilinear", unicycle, 11).fit_trajectories(collect_random(unicycle, 60, 40))
