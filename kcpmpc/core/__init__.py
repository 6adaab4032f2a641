"""Building blocks every layer uses: validation, atomic writes, JSON, parallel maps, progress, the protocols and the status vocabulary.

Modules: validation, atomic, jsonsafe, parallel, progress, protocols, status, plugins.
"""
from .validation import (MPC_OPTIONS, NotFittedError, check_array, check_choice, check_is_fitted, check_model_fits,
                         check_mpc_options, check_number, check_point, check_points, check_vector, did_you_mean,
                         is_number, show)
from .atomic import (OutputError, atomic_path, atomic_write, cache_root, check_writable, clean_stale, code_digest,
                     exclusive, package_digest)
from .jsonsafe import (loads, nesting_depth, value_depth)
from .parallel import (TaskError, add_parallel_arguments, check_jobs, dask_cluster, installed_kcpmpc, one_thread,
                       parallel_map)
from .progress import (ProgressMonitor, TERMINATIONS)
from .protocols import (ControlStep, Controller, LaserScan, Lift, MarginController, Model, Observation, Plant,
                        QPBackend, QPResult, Reference, ScanningPlant)
from .status import (Status)
from .plugins import (entry_point_label, entry_points, load_entry_point)

__all__ = ['MPC_OPTIONS', 'NotFittedError', 'check_array', 'check_choice', 'check_is_fitted',
           'check_model_fits', 'check_mpc_options', 'check_number', 'check_point', 'check_points',
           'check_vector', 'did_you_mean', 'is_number', 'show', 'OutputError', 'atomic_path', 'atomic_write',
           'cache_root', 'check_writable', 'clean_stale', 'code_digest', 'exclusive', 'package_digest',
           'loads', 'nesting_depth', 'value_depth', 'TaskError', 'add_parallel_arguments', 'check_jobs',
           'dask_cluster', 'installed_kcpmpc', 'one_thread', 'parallel_map', 'ProgressMonitor',
           'TERMINATIONS', 'ControlStep', 'Controller', 'LaserScan', 'Lift', 'MarginController', 'Model',
           'Observation', 'Plant', 'QPBackend', 'QPResult', 'Reference', 'ScanningPlant', 'Status',
           'entry_point_label', 'entry_points', 'load_entry_point']
