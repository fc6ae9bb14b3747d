"""nhcodegen: Neural Horizon MPC, defined in Python, generated as a C controller."""

from .errors import NetworkFileError, NhError, ProblemError
from .problem import Problem, load_problem

__version__ = "0.1.0"
__all__ = ["Problem", "load_problem", "NhError", "ProblemError", "NetworkFileError", "__version__"]
