"""Reading experiment descriptions (TOML) into validated parameters.

The schema is explicit: every table and key a config may hold is listed here with its type
and default, so an unknown key, a wrong type or an out-of-range value is an InputError that
names the file and the key.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from diffdem.errors import InputError
from diffdem.records import DataSpec
from diffdem.restitution import TENSION_VARIANTS
from diffdem.scenes.drop import DropParams, DropSetup

_NUM, _INT, _STR = "number", "integer", "string"

#: table -> key -> (type, DropParams field or None)
DROP_SCHEMA: dict[str, dict[str, tuple[str, str | None]]] = {
    "ball": {"radius": (_NUM, "radius"), "density": (_NUM, "density"),
             "youngs_modulus": (_NUM, "youngs_modulus"), "poisson_ratio": (_NUM, "poisson_ratio")},
    "plate": {"youngs_modulus": (_NUM, "plate_youngs_modulus"),
              "poisson_ratio": (_NUM, "plate_poisson_ratio")},
    "test": {"drop_height": (_NUM, "drop_height"), "gravity": (_NUM, "gravity"),
             "impacts": (_INT, None)},
    "contact": {"restitution": (_NUM, "restitution"), "friction": (_NUM, "friction"),
                "tension": (_STR, None)},
    "data": {"file": (_STR, None), "time_column": (_STR, None), "force_column": (_STR, None),
             "time_dataset": (_STR, None), "force_dataset": (_STR, None)},
    "fit": {"height_tolerance": (_NUM, None), "fit_modulus": (_STR, None),
            "start": (_NUM, None), "max_iterations": (_INT, None),
            "steps_per_contact": (_INT, None), "max_chi2_red": (_NUM, None)},
}


@dataclass(frozen=True)
class DropConfig:
    params: DropParams
    setup: DropSetup
    data: DataSpec
    fit: dict
    source: str  # the file it came from, or "<defaults>"


def _typed(value, kind: str, where: str):
    if kind == _NUM:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise InputError(f"{where} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise InputError(f"{where} must be finite, got {value!r}")
        return float(value)
    if kind == _INT:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where} must be an integer, got {value!r}")
        return value
    if not isinstance(value, str):
        raise InputError(f"{where} must be a string, got {value!r}")
    return value


def parse_drop_config(doc: dict, source: str = "<config>", base_dir: Path | None = None,
                      ) -> DropConfig:
    """Validate a parsed TOML document against DROP_SCHEMA."""
    fields: dict[str, float] = {}
    impacts, tension = 3, "allow"
    data: dict[str, object] = {}
    fit: dict[str, object] = {}
    for table, body in doc.items():
        if table not in DROP_SCHEMA:
            raise InputError(f"{source}: unknown table [{table}] (known: "
                             f"{', '.join(DROP_SCHEMA)})")
        if not isinstance(body, dict):
            raise InputError(f"{source}: '{table}' must be a table [{table}]")
        for key, value in body.items():
            where = f"{source}: {table}.{key}"
            if key not in DROP_SCHEMA[table]:
                raise InputError(f"{where} is not a known key (known in [{table}]: "
                                 f"{', '.join(DROP_SCHEMA[table])})")
            kind, target = DROP_SCHEMA[table][key]
            value = _typed(value, kind, where)
            if target is not None:
                fields[target] = value
            elif table == "test":
                impacts = value
            elif table == "contact":
                if value not in TENSION_VARIANTS:
                    raise InputError(f"{where} must be one of {TENSION_VARIANTS}, got {value!r}")
                tension = value
            elif table == "data":
                data[key] = value
            else:
                fit[key] = value
    if impacts < 1:
        raise InputError(f"{source}: test.impacts must be >= 1, got {impacts}")
    params = DropParams(**fields)
    try:
        params.checked(tension)
    except InputError as err:
        raise InputError(f"{source}: {err}") from None
    if "file" in data:
        path = Path(str(data["file"]))
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        data["file"] = path
    return DropConfig(params, DropSetup(impacts=impacts, tension=tension), DataSpec(**data), fit,
                      source)


def load_drop_config(path: str | Path | None) -> DropConfig:
    """Load a drop-test TOML; ``None`` gives the paper's test (the defaults of docs/drop.md)."""
    if path is None:
        return parse_drop_config({}, "<defaults>")
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such config file")
    try:
        with path.open("rb") as fh:
            doc = tomllib.load(fh)
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{path}: not valid TOML ({err})") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: cannot read ({err})") from None
    return parse_drop_config(doc, str(path), path.parent)
