"""The command line, the benchmark scripts' shared code and the figures.

Modules: cli, experiments, plotting.
"""

__all__ = []
