"""The command line, the benchmark scripts' shared code and the figures.

Modules: cli, experiments, plotting, cli_common, cli_data, cli_margins, cli_obstacles, cli_run.
"""

__all__ = []
