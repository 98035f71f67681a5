"""The LIGGGHTS input benchmarks/peers/run.py writes for a run in segments (LIGGGHTS itself
is not needed: the input text is checked)."""

import importlib.util
import shutil
from pathlib import Path

import pytest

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


def test_loop_times_read_each_runs_seconds_steps_and_pair_seconds():
    """The "Loop time" line of each run and the pair style's seconds under it, as LIGGGHTS
    3.8.0 writes them; a run stopped before its breakdown gives None for the pair."""
    log = ("Loop time of 69.3645 on 1 procs for 169728 steps with 1422 atoms, finish time x\n"
           "\n\nPair  time (%) = 32.3816 (46.6833)\nNeigh time (%) = 0.08 (0.1)\n"
           "Loop time of 159.858 on 2 procs for 266696 steps with 1422 atoms, finish time y\n"
           "\n\nPair  time (%) = 42.7804 (26.7615)\n"
           "Loop time of 4.4 on 1 procs for 499744 steps with 1422 atoms, finish time z\n")
    assert _peers().loop_times(log) == [(69.3645, 169728, 32.3816),
                                        (159.858, 266696, 42.7804), (4.4, 499744, None)]


@pytest.mark.slow  # ~20 s, and only where LIGGGHTS is installed (never a dependency)
@pytest.mark.skipif(shutil.which("liggghts") is None, reason="LIGGGHTS is not installed")
def test_a_liggghts_run_stopped_inside_the_drag_and_resumed_is_the_run_done_at_once(tmp_path):
    """The check behind the x1 peer run's records: stopped (SIGKILL) once the first drag
    segment's restart is written and run again, LIGGGHTS gives the straight run's records and
    end positions bit for bit (with the rod's move/mesh left out of a resumed input, as
    before 1917c42, the forces differ)."""
    res = _peers().check_resume(tmp_path)
    assert res["invocations"] == [1, 2]
    assert res["identical"], res["fields"]
