"""The command line's parser is built without the heavy libraries: ``kcpmpc --help`` (and every
subcommand's) imports neither scikit-learn, CasADi, SciPy nor matplotlib; the names it offers
(``kcpmpc.core.names``) are the registries' names; a hostile input file is refused before any of
them is imported."""
import json
import subprocess
import sys

import pytest

from kcpmpc.app.cli import registry_names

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
    """kcpmpc's own names as ``kcpmpc.core.names`` declares them (which the parser lists without
    importing the registries) are what the registries register once imported (a fresh process: no
    test's registrations); the lift names and the defaults are the libraries' by construction."""
    code = ("import json; import kcpmpc.integrations; from kcpmpc.core.names import REGISTRIES, OPTIONAL_NAMES;"
            "from kcpmpc.world import system_names; from kcpmpc.control import controller_names;"
            "from kcpmpc.prediction import predictor_names;"
            "print(json.dumps({'system': [list(REGISTRIES['system'][3]), system_names()],"
            "'controller': [list(REGISTRIES['controller'][3] + OPTIONAL_NAMES['controller'][1]),"  # IR-SIM is installed here
            " controller_names()],"
            "'predictor': [list(REGISTRIES['predictor'][3]), list(predictor_names())]}))")
    out = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                    check=True).stdout)
    for kind, (static, registered) in out.items():
        assert static == registered, kind


def test_a_name_registered_in_this_process_is_offered():
    from kcpmpc.control import register_controller, unregister_controller

    register_controller("probe_ctrl", lambda scenario, model, **kw: None, needs_model=False)
    try:
        assert registry_names()["controller"][-1] == "probe_ctrl"
    finally:
        unregister_controller("probe_ctrl")
    assert "probe_ctrl" not in registry_names()["controller"]


def _main_in_one_process(cases: dict, cwd=None):
    """``main(argv)`` of every case in one fresh interpreter: {name: exit status}, the heavy
    packages imported after all of them, and the lines written to stderr."""
    code = ("import json, sys\nfrom kcpmpc.app.cli import main\n"
            "status = {name: main(argv) for name, argv in json.loads(sys.argv[1]).items()}\n"
            f"print(json.dumps([status, sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r}))]))")
    out = subprocess.run([sys.executable, "-c", code, json.dumps(cases)], capture_output=True, text=True,
                         check=True, cwd=cwd)
    status, heavy = json.loads(out.stdout.strip().splitlines()[-1])
    return status, heavy, out.stderr.strip().splitlines()


def test_a_hostile_file_is_refused_before_any_heavy_import(tmp_path):
    """Every case of the hostile corpus (``tests/hostile_files.corpus``: scenarios, IR-SIM worlds,
    CSV and npz data, model files) is one line and exit status 2 from the light readers of
    ``kcpmpc.core.formats`` and ``kcpmpc.core.archive``: after all of them, in one process, none
    of the scientific stack has been imported."""
    import hostile_files as H

    cases = {name: argv for name, (argv, _) in H.corpus(tmp_path).items()}
    status, heavy, lines = _main_in_one_process(cases)
    assert status == {name: 2 for name in cases}
    assert heavy == []
    assert len(lines) == len(cases) and all(line.startswith("kcpmpc: error: ") for line in lines)


def test_an_unknown_scenario_name_is_refused_before_any_heavy_import(tmp_path):
    """``run``, ``sweep`` and ``record`` with a name that is no file, shipped example or world:
    one line listing the examples, and none of the scientific stack imported."""
    cases = {"run": ["run", "singel_obstacle"], "sweep": ["sweep", "nope.json"],
             "record": ["record", "nope", "--out", "x.csv"]}
    status, heavy, lines = _main_in_one_process(cases, cwd=tmp_path)
    assert status == {"run": 2, "sweep": 2, "record": 2} and heavy == []
    assert len(lines) == 3 and all("no such scenario file or shipped example" in line and
                                   "the examples are: " in line for line in lines)
    assert "did you mean 'single_obstacle'" in lines[0]
