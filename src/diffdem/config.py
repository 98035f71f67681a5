"""Reading experiment descriptions (TOML) into validated parameters.

Every table and key a config may hold is declared by its owner (:data:`DROP_TABLES` by the drop
scene, :data:`DATA_TABLE` by the record reader, :data:`FIT_TABLE` here for the drop fit's
settings) with its type, unit, default and bounds; :func:`diffdem.schema.validate` checks a
document against them, so an unknown key, a wrong type or an out-of-range value is an
InputError that names the file and the key, and the docs' key tables are written from the
same declarations.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from diffdem.errors import InputError
from diffdem.io.records import DATA_TABLE, DataSpec
from diffdem.scenes.bowl import BOWL_TABLES, PRESETS, BowlConfig
from diffdem.scenes.drop import DROP_FIELDS, DROP_TABLES, DropParams, DropSetup
from diffdem.schema import INTEGER, NUMBER, STRING, Key, validate

#: the drop fit's settings ([fit]); cross-key limits (start inside the variant's range, the
#: height tolerance below the drop height) are checked when a fit is planned
FIT_TABLE = {
    "start": Key(NUMBER, 0.6, "–", "initial e_n of the optimiser, above the variant's minimum "
                 "restitution. `--start` overrides it", lo=0.0, hi=1.0, open=(True, True)),
    "height_tolerance": Key(NUMBER, None, "m", "the release height is fitted within "
                            "`drop_height ± height_tolerance`, which must stay below "
                            "`drop_height`. `0` keeps it fixed at `drop_height`", lo=0.0,
                            default_text="20 % of `test.drop_height`"),
    "fit_modulus": Key(STRING, "auto", "–", "also fit a common factor on both Young's moduli "
                       "(i.e. on E_eq). `\"auto\"` fits it when the longest expected contact "
                       "spans at least 10 samples of the record; otherwise it is kept at 1",
                       choices=("auto", "yes", "no")),
    "max_iterations": Key(INTEGER, None, "–", "Levenberg-Marquardt iteration budget. Half (at "
                          "least 10) goes to the feature stage; the rest (at least 10) goes to "
                          "the sample stage, per start", lo=30, default_text="`60`"),
    "steps_per_contact": Key(INTEGER, None, "–", "contact-grid steps of the sample stage. The "
                             "feature stage always uses 1000; the error-correction step uses "
                             "twice this value", lo=200, hi=100_000, default_text="`4000`"),
    "max_chi2_red": Key(NUMBER, 4.0, "–", "largest reduced χ² accepted. Above it the fit "
                        "reports no e_n and the command exits 4", lo=1.0),
}
#: the [sensor] values (each fitted when omitted)
SENSOR_KEYS = ("plate_mass", "stiffness", "damping_ratio")
#: every table of a drop-test config
TABLES = {**DROP_TABLES, "data": DATA_TABLE, "fit": FIT_TABLE}


@dataclass(frozen=True)
class DropConfig:
    params: DropParams
    setup: DropSetup
    data: DataSpec
    fit: dict
    source: str  # the file it came from, or "<defaults>"
    sensor: dict = None  # the [sensor] table as given: "model" and the values it names

    @property
    def sensor_given(self) -> tuple[str, ...]:
        """The sensor values the config gives ([sensor] keys other than ``model``)."""
        return tuple(k for k in SENSOR_KEYS if k in (self.sensor or {}))


def parse_drop_config(doc: dict, source: str = "<config>", base_dir: Path | None = None,
                      ) -> DropConfig:
    """Validate a parsed TOML document against :data:`TABLES`."""
    values = validate(doc, TABLES, source, docs="docs/drop.md")
    params = DropParams(**{f: values[t][k] for (t, k), f in DROP_FIELDS.items()
                           if k in values[t]})
    tension = values["contact"]["tension"]
    sensor = dict(values["sensor"])
    given = [k for k in SENSOR_KEYS if k in sensor]
    # `drop` simulates the sensor when the config describes it whole
    simulate_sensor = sensor["model"] != "ideal" and len(given) == len(SENSOR_KEYS)
    try:
        params.checked(tension)
    except InputError as err:
        raise InputError(f"{source}: {err}") from None
    data = dict(values["data"])
    if "file" in data:
        path = Path(str(data["file"]))
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        data["file"] = path
    setup = DropSetup(impacts=values["test"]["impacts"], tension=tension,
                      sensor=simulate_sensor,
                      restitution_law=values["contact"]["restitution_law"])
    return DropConfig(params, setup, DataSpec(**data), values["fit"], source, sensor)


def read_toml(path: str | Path) -> dict:
    """A TOML file as a dict; InputError (naming the file) if it is missing or malformed."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such config file")
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{path}: not valid TOML ({err})") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: cannot read ({err})") from None


def load_bowl_config(path: str | Path | None, overrides: dict | None = None) -> BowlConfig:
    """Load a bowl TOML (``None``: the paper's scene); ``overrides`` = {(table, key): value}
    (command-line options) are validated like the file's own values."""
    doc = {} if path is None else read_toml(path)
    source = "<defaults>" if path is None else str(path)
    for (table, key), value in (overrides or {}).items():
        doc.setdefault(table, {})[key] = value
    preset = doc.get("run", {}).get("preset") if isinstance(doc.get("run"), dict) else None
    if isinstance(preset, str) and preset in PRESETS:  # another value: validate names it
        for (table, key), value in PRESETS[preset].items():
            if isinstance(doc.setdefault(table, {}), dict):
                doc[table].setdefault(key, value)
    values = validate(doc, BOWL_TABLES, source, docs="docs/bowl.md")
    packing = values["media"].get("packing")
    if packing is not None:
        packing = Path(packing)
        if not packing.is_absolute() and path is not None:
            packing = Path(path).parent / packing
    for key in ("bowl_stl", "rod_stl"):  # files are relative to the TOML, like the packing
        name = values["walls"].get(key)
        if name is not None and not Path(name).is_absolute() and path is not None:
            values["walls"][key] = str(Path(path).parent / name)
    return BowlConfig(values, packing, source)


def load_drop_config(path: str | Path | None) -> DropConfig:
    """Load a drop-test TOML; ``None`` gives the paper's test (the defaults of docs/drop.md)."""
    if path is None:
        return parse_drop_config({}, "<defaults>")
    return parse_drop_config(read_toml(path), str(path), Path(path).parent)
