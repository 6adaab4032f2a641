"""Names and defaults that the command line's parser offers and the libraries define, in one place.

The parser is built without importing the scientific stack (``kcpmpc --help`` imports no CasADi
nor scikit-learn), so the names it lists and the defaults it prints cannot be asked of the
registries; they are defined here, and the libraries take them from here: the lift families
(``kcpmpc.models.lifting``), the obstacle regions' ACI step (``kcpmpc.prediction``), the
calibration-shift actions (``kcpmpc.safety``), the MPC controllers and the registries' entry
point groups. ``REGISTRIES`` lists, per registry, where the registry lives and kcpmpc's own names
in it (the registries register those names themselves; tests/test_cli_imports.py checks that they
are these).
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Tuple

__all__ = ["EXAMPLES_DIR", "WORLDS_DIR", "shipped_names", "LIFT_NAMES", "DEFAULT_ACI_GAMMA", "SHIFT_ACTIONS", "MPC_CONTROLLERS", "SYSTEM_ENTRY_POINTS",
           "CONTROLLER_ENTRY_POINTS", "REGISTRIES", "OPTIONAL_NAMES"]

#: the folders of the shipped example scenarios (``NAME.json``) and IR-SIM worlds (``NAME.yaml``)
EXAMPLES_DIR = Path(__file__).resolve().parents[1] / "examples"
WORLDS_DIR = EXAMPLES_DIR / "irsim"


def shipped_names(folder: Path, suffix: str) -> List[str]:
    """The names (file stems) of a shipped folder's ``*suffix`` files, sorted."""
    return sorted(p.stem for p in folder.glob(f"*{suffix}"))


#: the built-in lifts' names (the command line's choices); ``auto`` chooses among the others
LIFT_NAMES = ("edmd", "bilinear", "mlp", "mlp-bilinear", "mlp-input", "saturation", "auto")

#: ``LaggedACI``'s step size by default (``kcpmpc run --obstacle-aci`` without a value): Gibbs &
#: Candes 2021's choice (gamma = 0.005 in their experiments)
DEFAULT_ACI_GAMMA = 0.005

#: what ``run --on-shift`` does when the calibration's health test reports a shift
SHIFT_ACTIONS = ("warn", "adapt", "stop")

#: kcpmpc's model-based controllers (reference generator + QP, soft QP, reference generator + NLP)
MPC_CONTROLLERS = ("rg", "soft", "nlp")

#: the entry point groups in which installed packages declare systems and controllers
SYSTEM_ENTRY_POINTS = "kcpmpc.systems"
CONTROLLER_ENTRY_POINTS = "kcpmpc.controllers"

#: per registry: its module, the function of that module listing its names, its entry point
#: group and the names kcpmpc itself registers there
REGISTRIES: Dict[str, Tuple[str, str, Optional[str], Tuple[str, ...]]] = {
    "system": ("kcpmpc.world.systems", "system_names", SYSTEM_ENTRY_POINTS, ("bicycle", "unicycle")),
    "controller": ("kcpmpc.control.controllers", "controller_names", CONTROLLER_ENTRY_POINTS,
                   (*MPC_CONTROLLERS, "cbf")),
    "predictor": ("kcpmpc.prediction.predictors", "predictor_names", None, ("cv", "ctrv", "learned")),
}
#: names registered where an optional package is installed: kind -> (package, names)
#: (``kcpmpc.integrations.irsim_run`` registers IR-SIM's behaviours as controllers)
OPTIONAL_NAMES: Dict[str, Tuple[str, Tuple[str, ...]]] = {"controller": ("irsim", ("dash", "rvo"))}
