"""The LIGGGHTS input benchmarks/peers/run.py writes for a run in segments (LIGGGHTS itself
is not needed: the input text is checked)."""

import importlib.util
from pathlib import Path

RUN = Path(__file__).resolve().parents[1] / "benchmarks" / "peers" / "run.py"


def _peers():
    spec = importlib.util.spec_from_file_location("peers_run", RUN)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_invocation_that_drags_turns_the_rod_before_its_first_drag_segment():
    """A restart file keeps a fix's state only where the input defines the fix again: an
    invocation resumed inside the drag that did not define the rod's move/mesh ran its whole
    drag with the rod standing still (LIGGGHTS' x1 run of session 18, F_n -0.44 N)."""
    peers = _peers()
    sc = peers.scene(0.01, 1.25, None)
    segments = [("settle", 10), ("settle", 10), ("drag", 10), ("drag", 10)]
    for start in range(len(segments)):
        lines = peers.liggghts_input(sc, 1e-3, segments, start).splitlines()
        runs = [k for k, line in enumerate(lines) if line.startswith("run ")]
        turns = [k for k, line in enumerate(lines) if "move/mesh mesh rod rotate" in line]
        first_drag = runs[max(0, 2 - start)]  # the run line of segment 2 (or of the first)
        assert len(turns) == 1, start
        assert runs[0] <= first_drag and turns[0] < first_drag, start
        if start < 2:  # the settle's segments run before the rod turns
            assert turns[0] > runs[0], start


def test_an_invocation_on_several_processes_cuts_the_box_before_reading_it():
    """LIGGGHTS reads ``processors`` only before the box exists (read_data / read_restart);
    left to itself it cuts the bowl across z, and the process holding the bed does most of
    the work. One process writes no grid at all (the serial input stays as it was)."""
    peers = _peers()
    sc = peers.scene(0.01, 1.25, None)
    segments = [("settle", 10), ("drag", 10)]
    for start in range(len(segments)):
        serial = peers.liggghts_input(sc, 1e-3, segments, start).splitlines()
        lines = peers.liggghts_input(sc, 1e-3, segments, start, procs=2).splitlines()
        assert not any(line.startswith("processors") for line in serial)
        grid = lines.index("processors * * 1")
        read = next(k for k, line in enumerate(lines) if line.startswith("read_"))
        assert grid < read, start
        assert [line for line in lines if line != "processors * * 1"] == serial
