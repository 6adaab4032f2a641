"""A typo on the command line gets one line naming the likely option, command or example."""
import pytest

from kcpmpc.app.cli import main
from kcpmpc.core import did_you_mean


@pytest.mark.parametrize("argv, expected", [
    (["run", "single_obstacle", "--confidnce", "0.9"],
     "unrecognized argument '--confidnce' (did you mean '--confidence'?); see 'kcpmpc run --help'"),
    (["run", "single_obstacle", "--confidance=0.9"],
     "unrecognized argument '--confidance=0.9' (did you mean '--confidence'?)"),
    (["rn", "single_obstacle"], "(did you mean 'run'?); see 'kcpmpc --help'"),
    (["run", "single_obstacel"],
     "single_obstacel: no such scenario file or shipped example (did you mean 'single_obstacle'?)"),
    (["run", "single_obstacle", "--controller", "nlpp"], "(did you mean 'nlp'?)"),
])
def test_misspellings_get_a_suggestion(argv, expected, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert expected in err
    assert err.count("\n") == 1 and err.startswith("kcpmpc: error: ")


def test_nothing_close_gets_no_guess(capsys):
    assert main(["run", "single_obstacle", "--zzzzzz"]) == 2
    err = capsys.readouterr().err
    assert "did you mean" not in err and "'--zzzzzz'" in err


def test_did_you_mean():
    assert did_you_mean("unicyle", ["bicycle", "unicycle"]) == " (did you mean 'unicycle'?)"
    assert did_you_mean("qqq", ["bicycle", "unicycle"]) == ""
    assert did_you_mean(3, [1, 2, 3]) == " (did you mean '3'?)"
