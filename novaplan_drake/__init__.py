"""NovaPlan and NovaFlow as one Drake systems diagram.

The package is organised one module per stage system (station, controllers,
trajectory sources, ...) with the algorithms they call in plain functions
beside them, and the model backends in their own subpackage. See README.md
for the quick start and docs/ for the design notes.
"""

__version__ = "0.1.0"
