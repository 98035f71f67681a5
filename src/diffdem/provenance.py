"""What produced a results file: machine, software versions, command, time.

Every results file that benchmarks/ or calibration/ writes carries this record, so a number
can be traced to the run that measured it.
"""

from __future__ import annotations

import datetime
import os
import platform
import shlex
import sys


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def provenance(argv: list[str] | None = None) -> dict:
    import jax
    import numpy as np

    devices = jax.devices()
    return {
        "command": " ".join(shlex.quote(a) for a in ([sys.executable] + (argv or sys.argv))),
        "utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": {
            "platform": platform.platform(),
            "cpu": _cpu_model(),
            "cpu_count": os.cpu_count(),
            "jax_backend": jax.default_backend(),
            "devices": [str(d) for d in devices],
        },
        "versions": {"python": platform.python_version(), "jax": jax.__version__,
                     "numpy": np.__version__},
        "x64": bool(jax.config.jax_enable_x64),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
