"""jaxforge: a JAX digital twin of a forging line's induction heater, and RL controllers for it.

Layers, imports pointing down only: physics -> twin -> env -> agents -> applications
(train.py, evaluate, search, deploy, bench).
"""

__version__ = "0.1.0"
