"""The notebooks run as tests (nbmake, see pyproject.toml): in their small version.

The kernel that nbmake starts for each notebook inherits this process's environment,
so ``JAXFLOW_SMALL=1`` here reaches the notebooks (unless the caller set it already).
"""

import os

os.environ.setdefault("JAXFLOW_SMALL", "1")
