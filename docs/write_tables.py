"""Rewrite the key tables of docs/drop.md from the declared config tables (diffdem.config).

Usage: python docs/write_tables.py   (tests/test_schema.py fails while the two differ)
"""

from pathlib import Path

from diffdem.config import TABLES
from diffdem.schema import replace_tables

path = Path(__file__).with_name("drop.md")
path.write_text(replace_tables(path.read_text(), TABLES))
print(f"wrote the key tables of {path}")
