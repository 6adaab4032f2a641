import os

import matplotlib
import pytest

matplotlib.use("Agg")


@pytest.fixture(scope="session", autouse=True)
def model_cache(tmp_path_factory, request):
    """Models trained by the tests are cached once per test run, never outside it: with
    pytest-xdist the workers share one cache (in the run's common temporary directory), and its
    entries' locks (``cached_model``) have each model trained by one worker only."""
    if getattr(request.config, "workerinput", None) is None:  # not an xdist worker
        path = tmp_path_factory.mktemp("kcpmpc-cache")
    else:
        path = tmp_path_factory.getbasetemp().parent / "kcpmpc-cache"
        path.mkdir(exist_ok=True)
    old = {k: os.environ.get(k) for k in ("KCPMPC_CACHE", "KCPMPC_COMPILE")}
    os.environ["KCPMPC_CACHE"] = str(path)
    # MPCSettings(compile=None) on CasADi's virtual machine: every distinct problem would be
    # compiled for seconds otherwise; the tests that compile say compile=True
    os.environ["KCPMPC_COMPILE"] = "0"
    yield path
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="session")
def unicycle():
    from kcpmpc.world.systems import Unicycle
    return Unicycle()


@pytest.fixture(scope="session")
def unicycle_bilinear(unicycle):
    """A bilinear model (p = 11) of the unicycle from 60 random episodes of 40 steps."""
    from kcpmpc.models.data import collect_random
    from kcpmpc.models.lifting import make_model
    return make_model("bilinear", unicycle, 11).fit_trajectories(collect_random(unicycle, 60, 40))
