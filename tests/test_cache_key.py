"""The default model's cache can never serve a stale model: its key covers the code of a user
system's dynamics (its class and the file beside it) and every kcpmpc module that training and
calibration use (``scenario.py``, which draws the calibration tasks, included).

Each case runs in a fresh interpreter (the user's system is registered there, and edited between
runs as a user would edit it) sharing one cache directory; the cache's files are the seam."""
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

# default models trained in fresh interpreters, several times
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]

ROBOT = '''
import numpy as np
from kcpmpc.world.systems import System

GAIN = {gain}


class CacheRobot(System):
    name = "cache_robot"
    state_names = ("x", "y", "theta")
    input_names = ("v", "omega")
    angle_indices = (2,)
    default_u_lower, default_u_upper = (-1.0, -2.0), (1.0, 2.0)
    sample_lower, sample_upper = (-3.0, -3.0, -3.1), (3.0, 3.0, 3.1)

    def step(self, x, u):
        return x + self.dt * np.array([GAIN * u[0] * np.cos(x[2]), GAIN * u[0] * np.sin(x[2]),
                                       {turn} * u[1]])
'''

SCRIPT = '''
import json
import numpy as np
import kcpmpc
from kcpmpc.world.scenario import parse_scenario
from kcpmpc.pipeline.cache import cache_dir
from kcpmpc.pipeline.calibration import default_model
from kcpmpc.world.systems import register_system
from cache_robot import CacheRobot

register_system("cache_robot", CacheRobot)
sc = parse_scenario({"system": {"name": "cache_robot"}, "start": [0, 0, 0], "targets": [[1, 0]],
                     "obstacles": [{"shape": "circle", "center": [0.5, 1.0], "radius": 0.2}]})
kw = dict(n_episodes=6, steps=20, n_calibration=1, progress=False)
model, _ = default_model(sc, **kw)
first = sorted(p.name for p in cache_dir().glob("*.kcp"))
again, _ = default_model(sc, **kw)
x, u = np.array([[0.0, 0.0, 0.3]]), np.array([[1.0, 1.0]])
print(json.dumps({"kcpmpc": kcpmpc.__file__, "files": first, "after_reuse": sorted(p.name for p in cache_dir().glob("*.kcp")),
                  "same": bool(np.array_equal(model.predict(x, u), again.predict(x, u))),
                  "prediction": model.predict(x, u)[0].tolist()}))
'''


def run(tmp_path, package_root, gain="1.0", turn="1.0"):
    (tmp_path / "user").mkdir(exist_ok=True)
    (tmp_path / "user" / "cache_robot.py").write_text(ROBOT.format(gain=gain, turn=turn))
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "PYTHONDONTWRITEBYTECODE": "1",
           "PYTHONPATH": f"{tmp_path / 'user'}{os.pathsep}{package_root}",
           "KCPMPC_CACHE": str(tmp_path / "cache"),
           "KCPMPC_COMPILE": "0"}   # the model cache is under test, not the compiled code's (half the CPU)
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(SCRIPT)], capture_output=True,
                          text=True, env=env, timeout=300, check=False, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_a_changed_dynamics_or_kcpmpc_module_is_never_served_from_the_cache(tmp_path):
    base = run(tmp_path, ROOT)
    assert len(base["files"]) == 1 and base["after_reuse"] == base["files"] and base["same"]

    # the user edits the dynamics of the same system name: a new entry, a different model
    turned = run(tmp_path, ROOT, turn="0.5")
    assert len(turned["files"]) == 2 and turned["prediction"] != base["prediction"]
    # learned from the new dynamics (to the ridge weight fit_model chooses on held-out rollouts)
    assert abs(turned["prediction"][2] - (0.3 + 0.1 * 0.5)) < 1e-3

    # ... or a constant beside the class, in the same file
    faster = run(tmp_path, ROOT, gain="1.5")
    assert len(faster["files"]) == 3 and faster["prediction"][0] > base["prediction"][0]

    # a copy of kcpmpc whose prose differs: a docstring and a comment of scenario.py (the
    # generator of the calibration tasks) and the docstring of a system class: still valid
    copy = tmp_path / "kcpmpc-copy"
    shutil.copytree(ROOT / "kcpmpc", copy / "kcpmpc", ignore=shutil.ignore_patterns("__pycache__"))
    scenario_py, systems_py = copy / "kcpmpc" / "world" / "scenario.py", copy / "kcpmpc" / "world" / "systems.py"
    text = scenario_py.read_text()
    scenario_py.write_text(text.replace('"""', '"""Edited prose. ', 1) + "\n# an edit\n")
    systems = systems_py.read_text()
    assert '"""Unicycle, forward Euler' in systems
    systems_py.write_text(systems.replace('"""Unicycle, forward Euler', '"""A unicycle (edited), forward Euler'))
    prose = run(tmp_path, copy)
    assert prose["kcpmpc"].startswith(str(copy))
    # the base robot again: its entry is reused, nothing new is written
    assert prose["files"] == faster["after_reuse"] and prose["prediction"] == base["prediction"]

    # ... and one whose code differs: a new entry
    scenario_py.write_text(text + "\n_EDITED = 1\n")
    edited = run(tmp_path, copy)
    assert len(edited["files"]) == 4


UNICYCLE = '''
import numpy as np
from kcpmpc.world.systems import System

TURN = {turn}


class Copied(System):
    """{doc}"""
    name = "copied"
    state_names = ("x", "y", "theta")
    input_names = ("v", "omega")
    angle_indices = (2,)
    default_u_lower, default_u_upper = (-1.0, -2.0), (1.0, 2.0)

    def dynamics(self, x, u, m):
        # {comment}
        px, py, th = x
        return [px + self.dt * u[0] * m.cos(th), py + self.dt * u[0] * m.sin(th), th + self.dt * TURN * u[1]]
'''


def _copied_system(tmp_path, name, **fields):
    import importlib.util

    path = tmp_path / f"{name}.py"
    path.write_text(UNICYCLE.format(**{"turn": "1.0", "doc": "A unicycle.", "comment": "the step", **fields}))
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # where inspect finds the class's source
    spec.loader.exec_module(module)
    return module.Copied()


def test_the_system_fingerprint_follows_its_step_not_its_prose(tmp_path, monkeypatch):
    from kcpmpc.pipeline.cache import system_fingerprint

    monkeypatch.setattr(sys, "modules", dict(sys.modules))

    base = system_fingerprint(_copied_system(tmp_path, "base"))
    prose = system_fingerprint(_copied_system(tmp_path, "prose", doc="Edited: a unicycle, Euler.",
                                              comment="a comment that says something else"))
    turned = system_fingerprint(_copied_system(tmp_path, "turned", turn="0.5"))
    assert base is not None and prose == base and turned != base


def test_the_code_digest_drops_docstrings_and_comments_and_keeps_every_number():
    from kcpmpc.core.atomic import code_digest

    code = 'def f(x):\n    """Twice x."""\n    return 2 * x  # double\n'
    assert code_digest(code) == code_digest('def f(x):\n    """Another text."""\n\n    return 2 * x\n')
    assert code_digest(code) == code_digest("def f(x):\n    return 2 * x\n")
    assert code_digest(code) != code_digest('def f(x):\n    """Twice x."""\n    return 3 * x\n')
    assert code_digest(code) != code_digest('def f(y):\n    """Twice x."""\n    return 2 * y\n')
    assert code_digest("x = 'a'\n") != code_digest("x = 'b'\n")  # a string that is a value counts


def test_the_model_cache_and_the_compiled_functions_share_one_root(tmp_path, monkeypatch):
    from kcpmpc.core.atomic import cache_root
    from kcpmpc.pipeline.cache import cache_dir

    monkeypatch.setenv("KCPMPC_CACHE", str(tmp_path / "c"))
    assert cache_dir() == cache_root() == tmp_path / "c"
    monkeypatch.delenv("KCPMPC_CACHE")
    assert cache_root() == Path.home() / ".cache" / "kcpmpc"


def test_package_digest_keeps_each_files_digest_by_its_bytes(tmp_path, monkeypatch):
    """``package_digest`` memoises each module's ``code_digest`` in the cache by the SHA-256 of
    the file's bytes: the same digest from an empty and from a filled memo, and a memo entry that
    is not a digest is recomputed, not trusted."""
    import json as json_
    from kcpmpc.core import atomic

    monkeypatch.setenv("KCPMPC_CACHE", str(tmp_path))
    atomic.package_digest.cache_clear()
    first = atomic.package_digest(("cli.py",))
    memo = json_.loads((tmp_path / "code_digests.json").read_text())
    assert memo and all(len(v) == 16 for v in memo.values())
    atomic.package_digest.cache_clear()
    assert atomic.package_digest(("cli.py",)) == first
    (tmp_path / "code_digests.json").write_text(json_.dumps({k: "not a digest" for k in memo}))
    atomic.package_digest.cache_clear()
    assert atomic.package_digest(("cli.py",)) == first
    atomic.package_digest.cache_clear()
