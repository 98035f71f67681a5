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
