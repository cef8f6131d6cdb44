"""What a timing record must say besides its numbers: the code that ran and the machine it ran on.

Speeds and, through float32 rounding, even one seed's learning result move with the CPU, so the records of the
benchmarks page (``zoo_table.py``, ``scale_agents.py``, ``env_speed.py``, ``train_spread.py --record``) keep
:func:`run_context` beside their runs.
"""

from __future__ import annotations

import os
import platform
import sys
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from tune_spread import code_version  # noqa: E402


def cpu_model() -> str:
    """:return: the CPU's model name (``/proc/cpuinfo`` on Linux; else what :mod:`platform` says)"""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def run_context() -> dict[str, Any]:
    """:return: the code version (library version, git commit) and the machine (CPU, cores, Python, torch)"""
    import numpy as np
    import torch as th

    return {
        "code": code_version(),
        "machine": {
            "cpu": cpu_model(),
            "cores": os.cpu_count(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "torch": th.__version__,
        },
    }
