"""Faults on purpose: an unstable chunk redone at a smaller step, a run killed with SIGKILL and
started again, resume files that are corrupt, truncated or of another config or version, two
processes on one output, a full disk. Small scenes (the 150-sphere bowl of test_bowl)."""

import errno
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

from diffdem import driver
from diffdem.cli import main
from diffdem.config import load_bowl_config
from diffdem.errors import InputError, Unstable
from diffdem.health import MIN_CONTACT_STEPS
from diffdem.io.checkpoint import load_checkpoint, save_checkpoint
from diffdem.io.lock import holding
from diffdem.scenes import bowl

SMALL = {("media", "count"): 150, ("rod", "bottom"): 0.004, ("run", "settle_time"): 0.02,
         ("run", "revolutions"): 0.08, ("run", "window_start"): 0.02,
         ("run", "window_end"): 0.08}
TOML = ("[media]\ncount = 150\n[rod]\nbottom = 0.004\n[run]\nsettle_time = 0.02\n"
        "revolutions = 0.08\nwindow_start = 0.02\nwindow_end = 0.08\n")
#: the first 10 ms of the small bowl (settling): two chunks
UNTIL = 0.01


@pytest.fixture(scope="module")
def scene():
    return bowl.scene(load_bowl_config(None, SMALL))


def at_dt(scene, dt_wanted):
    """The scene at a time step of about ``dt_wanted`` (s) with its record interval kept, as
    the input checks would never let through (the contacts unresolved)."""
    s = scene.schedule
    every = max(1, round(s.record_dt / dt_wanted))
    dt = s.record_dt / every
    return replace(scene, model=replace(scene.model, dt=dt),
                   schedule=replace(s, dt=dt, record_every=every),
                   steps_per_contact=scene.steps_per_contact * s.dt / dt)


@pytest.fixture(scope="module")
def unstable(scene):
    """The small bowl at four times the largest time step the checks accept (10 steps per
    contact at the scene's speeds: 2.5 here), recovered by halving."""
    largest = scene.schedule.dt * scene.steps_per_contact / MIN_CONTACT_STEPS
    bad = at_dt(scene, 4 * largest)
    assert bad.steps_per_contact < 0.3 * MIN_CONTACT_STEPS
    return bad, driver.run(bad, until=UNTIL)


def test_an_unstable_run_is_redone_at_half_the_step_and_says_so(unstable, scene):
    bad, res = unstable
    events = res["dt_events"]
    assert 1 <= len(events) <= bad.retries
    dt = bad.schedule.dt
    for k, e in enumerate(events):  # each halves the step it found, from the last good state
        assert e["dt_before_s"] == pytest.approx(dt / 2**k)
        assert e["dt_after_s"] == pytest.approx(dt / 2 ** (k + 1))
        assert e["cause"] and e["message"]
    assert res["dt"] == pytest.approx(dt / 2 ** len(events))
    # the records keep their interval; the steps are counted at the step that ran them
    rec = res["records"]
    np.testing.assert_allclose(np.diff(rec.time), bad.schedule.record_dt, rtol=1e-9)
    assert rec.time[-1] == pytest.approx(UNTIL, abs=bad.schedule.record_dt)
    assert res["steps"] == len(rec.time) * res["record_every"]
    assert np.all(np.isfinite(rec.wall_force_mean))


def test_with_the_recovery_off_the_error_names_a_step_that_works(unstable, scene):
    bad, res = unstable
    with pytest.raises(Unstable) as err:
        driver.run(bad, until=UNTIL, retries=0)
    msg = str(err.value)
    assert "unstable_retries = 0" in msg and err.value.cure_dt is not None
    cure = float(re.search(r"dt <= ([0-9.e+-]+) s", msg).group(1))
    assert cure == pytest.approx(err.value.cure_dt, rel=1e-2) and cure < bad.schedule.dt / 2
    good = driver.run(at_dt(scene, cure), until=UNTIL, retries=0)  # the advice holds
    assert good["dt_events"] == [] and np.all(np.isfinite(good["records"].wall_force_mean))


def test_a_recovered_run_killed_and_resumed_is_bit_identical(unstable, tmp_path):
    bad, res = unstable
    resume = tmp_path / "run.h5.resume"
    with pytest.raises(KeyboardInterrupt):
        driver.run(bad, until=UNTIL, resume_file=resume, stop_after=1)
    saved = load_checkpoint(resume)
    assert saved["dt_events"] and saved["done"] < len(res["records"].time)
    again = driver.run(bad, until=UNTIL, resume_file=resume)
    assert again["dt_events"] == res["dt_events"] and again["invocations"] == 2
    for field in ("time", "wall_force_mean"):
        np.testing.assert_array_equal(getattr(again["records"], field),
                                      getattr(res["records"], field))


# --- resume files that do not belong to the run ---------------------------------------------


@pytest.fixture(scope="module")
def started(tmp_path_factory):
    """A command's output folder with a resume file of the small bowl after one chunk."""
    folder = tmp_path_factory.mktemp("started")
    (folder / "small.toml").write_text(TOML)
    out = folder / "run.h5"
    cfg = load_bowl_config(folder / "small.toml")
    with pytest.raises(KeyboardInterrupt):
        driver.run(bowl.scene(cfg), resume_file=folder / "run.h5.resume", stop_after=1)
    return folder, out


def _command(folder, out, capsys, toml="small.toml"):
    code = main(["bowl", str(folder / toml), "--quiet", "--out", str(out)])
    return code, capsys.readouterr().err


@pytest.mark.parametrize("damage", ["garbage", "truncated", "version", "config"])
def test_a_resume_file_that_does_not_belong_is_refused_and_left_in_place(started, tmp_path,
                                                                         capsys, damage):
    folder, _ = started
    good = (folder / "run.h5.resume").read_bytes()
    out = tmp_path / "run.h5"
    resume = tmp_path / "run.h5.resume"
    toml = "small.toml"
    (tmp_path / toml).write_text(TOML)
    if damage == "garbage":
        resume.write_bytes(b"not a pickle at all\n" * 10)
    elif damage == "truncated":
        resume.write_bytes(good[: len(good) // 2])
    elif damage == "version":
        saved = load_checkpoint(folder / "run.h5.resume")
        save_checkpoint(resume, {**saved, "version": "0.0.1"})
    else:
        resume.write_bytes(good)
        (tmp_path / toml).write_text(TOML.replace("[rod]\n", "[rod]\nspeed = 0.4\n"))
    before = resume.read_bytes()
    code, err = _command(tmp_path, out, capsys, toml)
    assert code == 2, err
    assert str(resume) in err and "left in place" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert resume.read_bytes() == before and not out.exists()


def test_two_processes_cannot_write_one_output(started, tmp_path, capsys):
    (tmp_path / "small.toml").write_text(TOML)
    out = tmp_path / "run.h5"
    with holding(out):  # another process (a second open file description) holds the output
        code, err = _command(tmp_path, out, capsys)
    assert code == 2 and "another diffdem process" in err and str(out) in err
    assert not out.exists() and not (tmp_path / "run.h5.resume").exists()


def test_a_full_disk_is_a_clear_error_and_keeps_the_last_good_file(started, tmp_path, capsys,
                                                                    monkeypatch):
    folder, _ = started
    (tmp_path / "small.toml").write_text(TOML)
    resume = tmp_path / "run.h5.resume"
    resume.write_bytes((folder / "run.h5.resume").read_bytes())
    before = resume.read_bytes()
    import builtins

    import diffdem.io.checkpoint as ck

    class Full:  # the file a full disk gives: half of what is written, then ENOSPC
        def __init__(self, path, mode):
            self.fh = builtins.open(path, mode)

        def write(self, data):
            self.fh.write(data[: len(data) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

    monkeypatch.setattr(ck, "open", Full, raising=False)
    code, err = _command(tmp_path, tmp_path / "run.h5", capsys)
    assert code == 2 and "No space left on device" in err and "Traceback" not in err
    assert str(resume) in err and len(err.strip().splitlines()) == 1
    assert resume.read_bytes() == before  # the last good resume file, whole
    assert not list(tmp_path.glob(".*.partial"))
    monkeypatch.undo()
    assert load_checkpoint(resume)["done"] > 0


def test_a_run_killed_with_sigkill_resumes_to_the_uninterrupted_series(tmp_path):
    """The command killed (SIGKILL: no handler runs) after its second chunk was saved, then
    given again: the same force series, bit for bit, as a run never killed."""
    import h5py

    (tmp_path / "small.toml").write_text(TOML)
    cmd = [sys.executable, "-m", "diffdem", "bowl", str(tmp_path / "small.toml"), "--quiet"]
    env = {**os.environ, "DIFFDEM_COMPILE_CACHE": "0"}
    straight = tmp_path / "straight.h5"
    subprocess.run(cmd + ["--out", str(straight)], check=True, env=env, capture_output=True)
    out = tmp_path / "killed.h5"
    resume = tmp_path / "killed.h5.resume"
    proc = subprocess.Popen(cmd + ["--out", str(out)], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            if resume.is_file() and load_checkpoint(resume)["done"] >= 100:
                break
        except InputError:  # (a reader never sees half a file: it is renamed into place)
            raise
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not out.exists() and resume.is_file()
    subprocess.run(cmd + ["--out", str(out)], check=True, env=env, capture_output=True)
    with h5py.File(straight) as a, h5py.File(out) as b:
        for name in ("time_s", "F_n_N", "F_t_N", "F_z_N"):
            np.testing.assert_array_equal(b[f"force/{name}"][()], a[f"force/{name}"][()])


# --- spheres that leave the scene ----------------------------------------------------------


def test_a_sphere_out_of_the_bowl_is_taken_out_of_the_run_where_it_is(scene):
    """A sphere outside the bowl's wall (as one thrown over the rim lands) is counted, held
    where the chunk left it and taken out of every list; the checks no longer measure it."""
    R = 0.05
    x = np.array(scene.position)
    k = int(np.argmax(x[:, 2]))
    x[k] = (R + 3 * scene.radius[k], 0.0, 0.03)  # outside the wall, in the air
    out = replace(scene, position=x)
    res = driver.run(out, until=UNTIL)
    assert res["taken_out"] == 1
    run = res["run"]
    live = np.asarray(run.layout.live)
    assert not live[k] and live.sum() == len(x) - 1
    end = np.asarray(run.state.position)[k]
    assert np.all(np.asarray(run.state.velocity)[k] == 0)
    assert 0.0 < x[k, 2] - end[2] < 0.5 * 9.81 * 0.0051**2 + 1e-12  # it fell for one chunk only
    i, j = np.asarray(run.nbrs.pair_i), np.asarray(run.nbrs.pair_j)
    assert k not in set(i[i != j]) | set(j[i != j])
    for wp in run.nbrs.wall_pairs:
        if wp is not None:
            particle, triangle = (np.asarray(a) for a in wp)
            assert k not in set(particle[triangle >= 0])
    assert out.census(np.asarray(run.state.position), out.radius)["out_of_bowl"] == 1
