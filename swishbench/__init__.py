"""swishbench: EA's Swish neural cloth deformer as one pipeline on interchangeable backends.

Importing this package is cheap: no compute framework (torch, warp, numba) is imported
until a backend that needs it is chosen.
"""

__version__ = "0.1.0"

from swishbench.errors import SwishbenchError

__all__ = ["SwishbenchError", "__version__"]
