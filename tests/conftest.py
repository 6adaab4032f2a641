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
