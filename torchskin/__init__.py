"""torchskin: batched, differentiable character skinning for PyTorch.

The functional core lives in :mod:`torchskin.functional`, thin layers in :mod:`torchskin.nn`, the
glTF reader and writer in :mod:`torchskin.io`, the command line in :mod:`torchskin.cli`.
"""

from . import errors, functional, nn
from ._kernels.output_cache import clear as clear_output_cache
from ._kernels.output_cache import set_limit as set_output_cache_limit
from ._utils import enable_checks
from .errors import TorchskinError
from .io import Character, load

__version__ = "0.1.0"

__all__ = [
    "Character",
    "TorchskinError",
    "__version__",
    "clear_output_cache",
    "enable_checks",
    "errors",
    "functional",
    "load",
    "nn",
    "set_output_cache_limit",
]
