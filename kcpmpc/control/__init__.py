"""The MPC problem, QP back-ends, the controllers and their registry.

Modules: problem, qp, mpc, cbf, controllers, answer, compiled, fallback, mapped, perceived, qpdata, settings, slots, steps.
"""
from .problem import (CONSTRAINT_FORMS, FORMULATIONS, MPCProblem, QPStructure, SlotGroup, limit_bounds,
                      shared_problem, terminal_input)
from .qp import (DAQPBackend, OSQPBackend, PIQPBackend, QPResult, Status, make_qp_solver, qp_solver_names,
                 reference_solution, register_qp_solver, sparsity_matrix, unregister_qp_solver)
from .mpc import (MPC)
from .cbf import (CBFQP)
from .controllers import (CBFController, ControllerFactory, ENTRY_POINT_GROUP, MPCController, MPC_CONTROLLERS,
                          controller_names, controller_needs_model, make_controller, register_controller,
                          run_scenario, unregister_controller)
from .answer import (SAFETY_TOLERANCE, largest_violation, row_violation)
from .compiled import (MAX_COMPILED_BYTES, buffered, c_compiler, compiled, compiling)
from .fallback import (BrakingFallback, FallbackPlan, SolveCost, system_rollout)
from .mapped import (map_options, map_reach, map_slots, run_mapped)
from .perceived import (run_perceived)
from .qpdata import (QPEvaluator)
from .settings import (MPCSettings, task_settings)
from .slots import (ObstacleSlots)
from .steps import (DEADLINE_CAUSES, MPCStep, QPData, SLACK_ACTIVE, slack_active)

__all__ = ['CONSTRAINT_FORMS', 'FORMULATIONS', 'MPCProblem', 'QPStructure', 'SlotGroup', 'limit_bounds',
           'shared_problem', 'terminal_input', 'DAQPBackend', 'OSQPBackend', 'PIQPBackend', 'QPResult',
           'Status', 'make_qp_solver', 'qp_solver_names', 'reference_solution', 'register_qp_solver',
           'sparsity_matrix', 'unregister_qp_solver', 'MPC', 'CBFQP', 'CBFController', 'ControllerFactory',
           'ENTRY_POINT_GROUP', 'MPCController', 'MPC_CONTROLLERS', 'controller_names',
           'controller_needs_model', 'make_controller', 'register_controller', 'run_scenario',
           'unregister_controller', 'SAFETY_TOLERANCE', 'largest_violation', 'row_violation',
           'MAX_COMPILED_BYTES', 'buffered', 'c_compiler', 'compiled', 'compiling', 'BrakingFallback',
           'FallbackPlan', 'SolveCost', 'system_rollout', 'map_options', 'map_reach', 'map_slots',
           'run_mapped', 'run_perceived', 'QPEvaluator', 'MPCSettings', 'task_settings', 'ObstacleSlots',
           'DEADLINE_CAUSES', 'MPCStep', 'QPData', 'SLACK_ACTIVE', 'slack_active']
