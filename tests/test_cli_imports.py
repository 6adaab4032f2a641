"""The command line's parser is built without the heavy libraries: ``kcpmpc --help`` (and every
subcommand's) imports neither scikit-learn, CasADi, SciPy nor matplotlib; the names it offers
are the registries' names."""
import json
import subprocess
import sys

import pytest

from kcpmpc.app.cli import LIFT_CHOICES, registry_names

HEAVY = ("sklearn", "casadi", "scipy", "matplotlib", "shapely", "joblib")

PROBE = """
import json, sys
from kcpmpc.app.cli import main
try:
    main({argv!r})
except SystemExit:
    pass
print(json.dumps(sorted({{m.split('.')[0] for m in sys.modules}} & set({heavy!r}))))
"""


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["train", "--help"],
                                  ["calibrate", "--help"], ["record", "--help"],
                                  ["calibrate-obstacles", "--help"],
                                  ["run", "no_such_file.json", "--model", "missing.kcp"]])
def test_help_and_bad_input_import_no_heavy_library(argv):
    out = subprocess.run([sys.executable, "-c", PROBE.format(argv=argv, heavy=HEAVY)],
                         capture_output=True, text=True, check=True)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []
    if argv[-1] == "missing.kcp":   # refused before the heavy imports, in one line
        assert out.stderr == "kcpmpc: error: missing.kcp: no such file\n"


def test_the_parser_names_are_the_registries_names():
    """kcpmpc's own names as the parser lists them without importing the registries equal what
    the registries list once imported (a fresh process: no test's registrations)."""
    code = ("import json; import kcpmpc.integrations; from kcpmpc.app.cli import _REGISTRIES, _OPTIONAL_NAMES;"
            "_REGISTRIES['controller'] = (*_REGISTRIES['controller'][:3],"
            " _REGISTRIES['controller'][3] + _OPTIONAL_NAMES['controller'][1]);"  # IR-SIM is installed here
            "from kcpmpc.world import system_names; from kcpmpc.control import controller_names;"
            "from kcpmpc.prediction import predictor_names; from kcpmpc.models import LIFT_NAMES;"
            "print(json.dumps({'system': [list(_REGISTRIES['system'][3]), system_names()],"
            "'controller': [list(_REGISTRIES['controller'][3]), controller_names()],"
            "'predictor': [list(_REGISTRIES['predictor'][3]), list(predictor_names())],"
            "'lift': [list(LIFT_NAMES), list(LIFT_NAMES)]}))")
    out = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                    check=True).stdout)
    for kind, (static, registered) in out.items():
        assert static == registered, kind
    assert list(LIFT_CHOICES) == out["lift"][0]


def test_defaults_written_out_in_the_parser_are_the_libraries():
    """The parser writes some library defaults out (so --help imports nothing heavy): they must
    be the library's own."""
    from kcpmpc.app.cli import OBSTACLE_ACI_GAMMA
    from kcpmpc.prediction import DEFAULT_ACI_GAMMA
    assert OBSTACLE_ACI_GAMMA == DEFAULT_ACI_GAMMA


def test_a_name_registered_in_this_process_is_offered():
    from kcpmpc.control import register_controller, unregister_controller

    register_controller("probe_ctrl", lambda scenario, model, **kw: None, needs_model=False)
    try:
        assert registry_names()["controller"][-1] == "probe_ctrl"
    finally:
        unregister_controller("probe_ctrl")
    assert "probe_ctrl" not in registry_names()["controller"]
