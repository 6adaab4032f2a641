"""Building blocks every layer uses: validation, atomic writes, JSON, parallel maps, progress, the protocols and the status vocabulary.

Modules: validation, atomic, jsonsafe, parallel, progress, protocols, status, plugins, archive, files, formats, names.
"""
from .validation import (MPC_OPTIONS, NotFittedError, available_memory, bounded, check_array, check_choice,
                         check_fields, check_is_fitted, check_memory, check_model_fits, check_mpc_options,
                         check_number, check_point, check_points, check_terminal, check_vector, did_you_mean,
                         format_number, is_number, one_line, show)
from .atomic import (OutputError, atomic_path, atomic_write, cache_root, check_writable, clean_stale, code_digest,
                     exclusive, package_digest)
from .jsonsafe import (RESULT_DIGITS, dumps, loads, nesting_depth, rounded, value_depth)
from .parallel import (TaskError, add_parallel_arguments, check_jobs, dask_cluster, default_jobs, installed_kcpmpc,
                       one_thread, parallel_map)
from .progress import (ProgressMonitor, TERMINATIONS)
from .protocols import (ControlStep, Controller, LaserScan, Lift, MarginController, Model, Observation, Plant,
                        Predictor, QPBackend, QPResult, Reference, ScanningPlant)
from .status import (Fallback, Status)
from .plugins import (Registry, callable_factory, entry_point_label, entry_point_names, entry_points,
                      load_entry_point)
from .archive import (MAX_ARRAYS, MAX_ARRAY_BYTES, MAX_EXTRA_DEPTH, MAX_HEADER_BYTES, MAX_HEADER_DEPTH,
                      MAX_MODEL_BYTES, MAX_TOTAL_BYTES, MODEL_DTYPES, MODEL_FORMAT, MODEL_READ_VERSIONS,
                      MODEL_VERSION, ModelArchive, ModelFileError, canonical_json, first_line, read_model_archive)
from .files import (EXPANSION_FLOOR, InputFileError, MAX_EXPANSION, check_file, check_numbers, load_npz, load_yaml,
                    read_bytes)
from .formats import (BAG_SUFFIXES, CsvTable, MAX_BAG_BYTES, MAX_BAG_MESSAGES, MAX_CSV_BYTES, MAX_EPISODE_ID,
                      MAX_MAP_BYTES, MAX_MAP_CELLS, MAX_MAP_YAML_BYTES, MAX_MAP_YAML_NESTING, MAX_MAP_YAML_NODES,
                      MAX_METADATA_BYTES, MAX_NPZ_ARRAY_BYTES, MAX_NPZ_BYTES, MAX_OBSTACLES, MAX_SCENARIO_BYTES,
                      MAX_SCENARIO_NESTING, MAX_TARGETS, MAX_VERTICES, MAX_WORLD_BYTES, MAX_WORLD_NESTING,
                      MAX_WORLD_NODES, NPZ_MEMBERS, bag_files, check_map_block, check_scenario_limits,
                      open_map_image, read_csv_table, read_map_yaml_document, read_npz_arrays,
                      read_scenario_document, read_world_document)
from .names import (CONTROLLER_ENTRY_POINTS, DEFAULT_ACI_GAMMA, EXAMPLES_DIR, LIFT_NAMES, MPC_CONTROLLERS,
                    OPTIONAL_NAMES, REGISTRIES, SHIFT_ACTIONS, SYSTEM_ENTRY_POINTS, WORLDS_DIR, shipped_names)

__all__ = ['MPC_OPTIONS', 'NotFittedError', 'available_memory', 'bounded', 'check_array', 'check_choice',
           'check_fields', 'check_is_fitted', 'check_memory', 'check_model_fits', 'check_mpc_options',
           'check_number', 'check_point', 'check_points', 'check_terminal', 'check_vector', 'did_you_mean',
           'format_number', 'is_number', 'one_line', 'show', 'OutputError', 'atomic_path', 'atomic_write',
           'cache_root', 'check_writable', 'clean_stale', 'code_digest', 'exclusive', 'package_digest',
           'RESULT_DIGITS', 'dumps', 'loads', 'nesting_depth', 'rounded', 'value_depth', 'TaskError',
           'add_parallel_arguments', 'check_jobs', 'dask_cluster', 'default_jobs', 'installed_kcpmpc',
           'one_thread', 'parallel_map', 'ProgressMonitor', 'TERMINATIONS', 'ControlStep', 'Controller',
           'LaserScan', 'Lift', 'MarginController', 'Model', 'Observation', 'Plant', 'Predictor',
           'QPBackend', 'QPResult', 'Reference', 'ScanningPlant', 'Fallback', 'Status', 'Registry',
           'callable_factory', 'entry_point_label', 'entry_point_names', 'entry_points', 'load_entry_point',
           'MAX_ARRAYS', 'MAX_ARRAY_BYTES', 'MAX_EXTRA_DEPTH', 'MAX_HEADER_BYTES', 'MAX_HEADER_DEPTH',
           'MAX_MODEL_BYTES', 'MAX_TOTAL_BYTES', 'MODEL_DTYPES', 'MODEL_FORMAT', 'MODEL_READ_VERSIONS',
           'MODEL_VERSION', 'ModelArchive', 'ModelFileError', 'canonical_json', 'first_line',
           'read_model_archive', 'EXPANSION_FLOOR', 'InputFileError', 'MAX_EXPANSION', 'check_file',
           'check_numbers', 'load_npz', 'load_yaml', 'read_bytes', 'BAG_SUFFIXES', 'CsvTable',
           'MAX_BAG_BYTES', 'MAX_BAG_MESSAGES', 'MAX_CSV_BYTES', 'MAX_EPISODE_ID', 'MAX_MAP_BYTES',
           'MAX_MAP_CELLS', 'MAX_MAP_YAML_BYTES', 'MAX_MAP_YAML_NESTING', 'MAX_MAP_YAML_NODES',
           'MAX_METADATA_BYTES', 'MAX_NPZ_ARRAY_BYTES', 'MAX_NPZ_BYTES', 'MAX_OBSTACLES',
           'MAX_SCENARIO_BYTES', 'MAX_SCENARIO_NESTING', 'MAX_TARGETS', 'MAX_VERTICES', 'MAX_WORLD_BYTES',
           'MAX_WORLD_NESTING', 'MAX_WORLD_NODES', 'NPZ_MEMBERS', 'bag_files', 'check_map_block',
           'check_scenario_limits', 'open_map_image', 'read_csv_table', 'read_map_yaml_document',
           'read_npz_arrays', 'read_scenario_document', 'read_world_document', 'CONTROLLER_ENTRY_POINTS',
           'DEFAULT_ACI_GAMMA', 'EXAMPLES_DIR', 'LIFT_NAMES', 'MPC_CONTROLLERS', 'OPTIONAL_NAMES',
           'REGISTRIES', 'SHIFT_ACTIONS', 'SYSTEM_ENTRY_POINTS', 'WORLDS_DIR', 'shipped_names']
