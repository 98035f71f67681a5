"""constraints.txt rebuilds a tested environment: it pins every declared dependency to one
version, each inside the range pyproject.toml declares (so ``-c constraints.txt`` can never
ask pip for something the project itself rules out)."""

from pathlib import Path

from packaging.specifiers import SpecifierSet
from packaging.version import Version

ROOT = Path(__file__).parents[1]


def test_constraints_pin_every_declared_dependency_within_its_range(declared_requirements,
                                                                     constraint_pins):
    assert constraint_pins, "constraints.txt is missing or empty (bash .ci/write-constraints)"
    for req in declared_requirements:
        name = req.name.lower().replace("_", "-")
        assert name in constraint_pins, f"constraints.txt does not pin {req.name}"
        assert Version(constraint_pins[name]) in SpecifierSet(str(req.specifier)), (
            f"constraints.txt pins {name}=={constraint_pins[name]}, outside {req.specifier}")


def test_constraints_are_exact_pins_and_leave_diffdem_itself_out():
    lines = [ln.strip() for ln in (ROOT / "constraints.txt").read_text().splitlines()]
    pins = [ln for ln in lines if ln and not ln.startswith("#")]
    assert all("==" in ln and ";" not in ln and " " not in ln for ln in pins), pins
    names = [ln.split("==")[0].lower() for ln in pins]
    assert len(names) == len(set(names)) and "diffdem" not in names
