"""Rewrite the key tables of docs/drop.md, docs/bowl.md, docs/calibrate.md and docs/drum.md
from the declared config tables.

Usage: python docs/write_tables.py   (tests/test_schema.py fails while they differ)
"""

from pathlib import Path

from diffdem.calibrate.joint import TABLES as CALIBRATE_TABLES
from diffdem.config import TABLES
from diffdem.scenes.bowl import BOWL_TABLES
from diffdem.scenes.drum import DRUM_TABLES
from diffdem.schema import replace_tables

for name, tables in (("drop.md", TABLES), ("bowl.md", BOWL_TABLES),
                     ("calibrate.md", CALIBRATE_TABLES), ("drum.md", DRUM_TABLES)):
    path = Path(__file__).with_name(name)
    path.write_text(replace_tables(path.read_text(), tables))
    print(f"wrote the key tables of {path}")
