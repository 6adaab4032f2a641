"""The one closed loop: any controller on any plant, one RunResult.

Modules: closedloop.
"""
from .closedloop import (OnlineMargin, RunResult, Task, run)

__all__ = ['OnlineMargin', 'RunResult', 'Task', 'run']
