"""The MPC problem, QP back-ends, the controllers and their registry.

Modules: problem, qp, mpc, cbf, controllers, perceived, mapped.
"""
from .problem import (CONSTRAINT_FORMS, FORMULATIONS, MPCProblem, QPStructure, SlotGroup, shared_problem)
from .qp import (DAQPBackend, OSQPBackend, PIQPBackend, QPResult, Status, make_qp_solver, qp_solver_names,
                 reference_solution, register_qp_solver, unregister_qp_solver)
from .mpc import (MPC, MPCSettings, MPCStep, QPData)
from .cbf import (CBFQP)
from .controllers import (CBFController, ControllerFactory, ENTRY_POINT_GROUP, MPCController, MPC_CONTROLLERS,
                          controller_names, controller_needs_model, make_controller, register_controller,
                          run_scenario, unregister_controller)
from .mapped import (map_options, map_slots, run_mapped)
from .perceived import (run_perceived)

__all__ = ['CONSTRAINT_FORMS', 'FORMULATIONS', 'MPCProblem', 'QPStructure', 'SlotGroup', 'shared_problem',
           'DAQPBackend', 'OSQPBackend', 'PIQPBackend', 'QPResult', 'Status', 'make_qp_solver',
           'qp_solver_names', 'reference_solution', 'register_qp_solver', 'unregister_qp_solver', 'MPC',
           'MPCSettings', 'MPCStep', 'QPData', 'CBFQP', 'CBFController', 'ControllerFactory',
           'ENTRY_POINT_GROUP', 'MPCController', 'MPC_CONTROLLERS', 'controller_names',
           'controller_needs_model', 'make_controller', 'register_controller', 'run_scenario',
           'unregister_controller', 'run_perceived', 'run_mapped', 'map_slots', 'map_options']
