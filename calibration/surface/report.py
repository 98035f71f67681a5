"""What every study here writes: its JSON and Markdown here, each whole or not at all, with
the machine, the versions and the command that wrote them."""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def saved(doc: dict, stem: str, markdown) -> None:
    """``doc`` with what produced it written to ``stem``.json and, through ``markdown(doc)``,
    ``stem``.md here; the Markdown printed too."""
    from diffdem import __version__
    from diffdem.io._atomic import replacing
    from diffdem.provenance import provenance

    doc.update(provenance=provenance(sys.argv), command=" ".join(["python", *sys.argv]),
               diffdem_version=__version__)
    with replacing(HERE / f"{stem}.json") as tmp:
        Path(tmp).write_text(json.dumps(doc, indent=2) + "\n")
    text = markdown(doc)
    with replacing(HERE / f"{stem}.md") as tmp:
        Path(tmp).write_text(text)
    print(text)


def heading(title: str, script: str) -> list[str]:
    """A results page's title lines."""
    return [f"# {title} (written by calibration/surface/{script}; do not edit)", ""]


def wrote(doc: dict) -> str:
    """The sentence that says what wrote a results page (its text goes on after it)."""
    p = doc["provenance"]
    return (f"`{doc['command']}`, {p['utc']}, {p['machine']['cpu']}, diffdem "
            f"{doc['diffdem_version']}, jax {p['versions']['jax']}.")
