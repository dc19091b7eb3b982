"""Shared pytest set-up.

float64 is switched on before anything imports JAX (the solver requires it), and the
repository root is importable without an install.
"""

import os
import sys

os.environ.setdefault("JAX_ENABLE_X64", "1")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
