"""diffdem: a JAX-differentiable Discrete Element Method for calibrating granular contacts.

Float64 is the default (CPU). Set ``DIFFDEM_PRECISION=float32`` in the environment before the
first import to run in float32 (its accuracy cost is measured in benchmarks/).
"""

import os as _os

import jax as _jax

PRECISION = _os.environ.get("DIFFDEM_PRECISION", "float64")
if PRECISION not in ("float64", "float32"):
    import sys as _sys

    from diffdem.errors import InputError as _InputError

    _message = f"DIFFDEM_PRECISION must be 'float64' or 'float32', got {PRECISION!r}"
    if _os.path.basename(_sys.argv[0]) == "diffdem":  # the console script: one line, exit 2
        _sys.stderr.write(f"diffdem: error: {_message}\n")
        raise SystemExit(2)
    raise _InputError(_message)
_jax.config.update("jax_enable_x64", PRECISION == "float64")

from diffdem.compilation import configure_small_loops as _configure_small_loops  # noqa: E402

_configure_small_loops()  # before any backend starts: XLA reads XLA_FLAGS once

from diffdem.errors import InputError, SimulationError  # noqa: E402
from diffdem.materials import CERAMIC, STEEL, Material  # noqa: E402

__version__ = "0.1.0"
__all__ = ["CERAMIC", "STEEL", "InputError", "Material", "PRECISION", "SimulationError"]
