"""Faults on purpose, the larger campaign than CI's (tests/test_faults.py,
tests/test_generated_input.py): every command that saves resume files killed with SIGKILL at
several points and given again until it ends, its outputs compared with an uninterrupted run's
bit for bit; resume files cut short, bytes flipped, another version's; two processes started
on one output; a file-size limit (RLIMIT_FSIZE, the kernel refusing a write as a full disk
does) under a run; and the generated-input test with many more examples. Writes
benchmarks/results/faults_cpu.json and .md: how many faults and inputs were tried, and whether
anything was lost (a kill whose restart did not end with the uninterrupted outputs, a damaged
resume file that was overwritten or gave anything but exit 2, a half-written file).

    python benchmarks/faults.py                 # about 20 minutes on 2 cores
    python benchmarks/faults.py --kills 2 --examples 100   # shorter
"""

from __future__ import annotations

import argparse
import json
import os
import random
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from harness import heading, saved

ROOT = Path(__file__).resolve().parents[1]
#: the small bowl of the tests: 150 spheres, 0.045 s (a few chunks of 5 ms)
SMALL_BOWL = ("[media]\ncount = 150\n[rod]\nbottom = 0.004\n[run]\nsettle_time = 0.02\n"
              "revolutions = 0.08\nwindow_start = 0.02\nwindow_end = 0.08\n")
#: the small drum of tests/test_drum.py
SMALL_DRUM = ("[drum]\nradius = 0.025\nlength = 0.01\nfill = 0.3\n[media]\nradius = 0.002\n"
              "[run]\nsettle_time = 0.15\nrevolutions = 0.3\nwindow_start = 0.1\n"
              "window_end = 0.3\nrecord_interval = 2e-3\nstiffness_scale = 0.001\n")


def cli(*args) -> list[str]:
    return [sys.executable, "-m", "diffdem", *map(str, args)]


def env() -> dict:
    return {**os.environ, "DIFFDEM_COMPILE_CACHE": "0"}


def campaign_cases(folder: Path) -> dict:
    """name -> (command, the files whose bytes or numbers must match, resume files watched)."""
    (folder / "bowl.toml").write_text(SMALL_BOWL)
    (folder / "batch.toml").write_text(SMALL_BOWL + "replicas = 2\n")
    (folder / "drum.toml").write_text(SMALL_DRUM)
    (folder / "cal.toml").write_text('[bowl]\nconfig = "bowl.toml"\nvalues = [0.1, 0.6]\n'
                                     'runs = "RUNS"\n')
    return {
        "bowl --out": (["bowl", "bowl.toml", "--quiet", "--out", "OUT/run.h5"], "h5"),
        "bowl --out, 2 replicas (one vmapped batch)": (
            ["bowl", "batch.toml", "--quiet", "--out", "OUT/run.h5"], "h5"),
        "drum --out": (["drum", "drum.toml", "--quiet", "--out", "OUT/run.h5"], "h5"),
        "calibrate (its bowl runs)": (["calibrate", "CAL", "--json", "--quiet", "--out",
                                       "OUT/cal.json"], "json"),
        "sensitivity bowl --out": (["sensitivity", "bowl", "bowl.toml", "--segments", "2",
                                    "--segment-steps", "200", "--out", "OUT/sens"], "sens"),
    }


def _argv(args, folder: Path, out: Path) -> list[str]:
    cal = out / "cal.toml"
    if "CAL" in args:  # a calibration whose runs folder lies in this output
        cal.write_text((folder / "cal.toml").read_text().replace("RUNS", str(out / "runs"))
                       .replace('"bowl.toml"', f'"{folder / "bowl.toml"}"'))
    return cli(*[str(cal) if a == "CAL" else str(folder / a) if a.endswith(".toml")
                 else a.replace("OUT", str(out)) for a in args])


def outputs_of(kind: str, out: Path) -> dict:
    """The numbers a case's outputs hold (arrays as lists), to compare runs bit for bit."""
    if kind == "h5":
        import h5py

        with h5py.File(out / "run.h5") as fh:
            group = "force" if "force" in fh else "series"
            return {k: fh[f"{group}/{k}"][()].tolist() for k in fh[group]}
    if kind == "json":  # the numbers (the runs' paths differ from one output to the other)
        doc = json.loads((out / "cal.json").read_text())
        runs = [{k: v for k, v in r.items() if not isinstance(v, str)}
                for r in doc["bowl"]["runs"]]
        return {"runs": runs, "parameters": doc["parameters"]}
    doc = json.loads((out / "sens" / "sensitivity.json").read_text())
    return {"values": doc["values"], "sensitivities": doc["sensitivities"]}


def resume_files(out: Path) -> list[Path]:
    return [p for p in out.rglob("*.resume") if not p.name.startswith(".")]


def killed_until_done(argv, out: Path, kills: int, rng) -> tuple[int, int]:
    """Run ``argv``, SIGKILL it ``kills`` times (each a random while after a resume file
    appeared or changed), start it again each time; (kills made, exit code at the end)."""
    made = 0
    for _ in range(kills):
        proc = subprocess.Popen(argv, env=env(), stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        seen = {p: p.stat().st_mtime_ns for p in resume_files(out)}
        deadline = time.monotonic() + 600
        while proc.poll() is None and time.monotonic() < deadline:
            now = {p: p.stat().st_mtime_ns for p in resume_files(out)}
            if now != seen:  # a new save: kill at a random moment in the next chunk
                time.sleep(rng.uniform(0.0, 0.6))
                break
            time.sleep(0.05)
        if proc.poll() is not None:
            break  # it ended before it could be killed
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        made += 1
    code = subprocess.run(argv, env=env(), stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL).returncode
    return made, code


def sigkill_campaign(folder: Path, kills: int, rng) -> list[dict]:
    rows = []
    for name, (args, kind) in campaign_cases(folder).items():
        straight = folder / f"straight_{len(rows)}"
        straight.mkdir()
        code = subprocess.run(_argv(args, folder, straight), env=env(), capture_output=True,
                              text=True)
        if code.returncode not in (0, 4):  # calibrate may refuse a value (exit 4), by design
            rows.append({"case": name, "error": code.stderr[-400:]})
            continue
        want = outputs_of(kind, straight)
        out = folder / f"killed_{len(rows)}"
        out.mkdir()
        made, end = killed_until_done(_argv(args, folder, out), out, kills, rng)
        same = end == code.returncode and outputs_of(kind, out) == want
        rows.append({"case": name, "kills": made, "exit": end, "identical": same})
        print(f"  {name}: {made} kills, exit {end}, identical {same}", flush=True)
    return rows


def killed_after_first_save(toml: Path, out: Path) -> Path:
    """``diffdem bowl TOML --out OUT`` killed (SIGKILL) once its first resume file is saved:
    the resume file, as a run killed there leaves it."""
    proc = subprocess.Popen(cli("bowl", toml, "--quiet", "--out", out), env=env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    resume = out.with_name(out.name + ".resume")
    while proc.poll() is None and not resume.is_file():
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return resume


def damaged_resume_campaign(folder: Path, trials: int, rng) -> dict:
    """A resume file cut at a random length, with random bytes flipped, or of another
    version: exit 2, one line, the file left as it was, no output written."""
    from diffdem.io.checkpoint import load_checkpoint, save_checkpoint

    base = folder / "damage"
    base.mkdir()
    (base / "bowl.toml").write_text(SMALL_BOWL)
    (base / "good").mkdir()
    resume = killed_after_first_save(base / "bowl.toml", base / "good" / "run.h5")
    good = resume.read_bytes()
    tried = refused = 0
    bad = []
    for k in range(trials):
        how = ("cut", "flip", "version")[k % 3]
        data = bytearray(good)
        if how == "cut":
            data = data[: rng.randrange(0, len(data))]
        elif how == "flip":
            for _ in range(rng.randint(1, 8)):
                data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        else:
            other = base / "other.resume"
            save_checkpoint(other, {**load_checkpoint(resume), "version": "0.0.0-other"})
            data = bytearray(other.read_bytes())
        out = base / f"case_{k}"
        out.mkdir()
        (out / "run.h5.resume").write_bytes(bytes(data))
        r = subprocess.run(cli("bowl", base / "bowl.toml", "--quiet", "--out", out / "run.h5"),
                           env=env(), capture_output=True, text=True)
        tried += 1
        same = (out / "run.h5.resume").read_bytes() == bytes(data)
        if r.returncode == 2 and same and len(r.stderr.strip().splitlines()) == 1:
            refused += 1
        else:
            bad.append({"how": how, "exit": r.returncode, "left_in_place": same,
                        "stderr": r.stderr[-300:]})
    return {"tried": tried, "refused_exit_2": refused, "failures": bad}


def lock_campaign(folder: Path, trials: int) -> dict:
    """Two processes on one output at once: one runs, the other is refused (exit 2)."""
    base = folder / "lock"
    base.mkdir()
    (base / "bowl.toml").write_text(SMALL_BOWL)
    ok = 0
    rows = []
    for k in range(trials):
        out = base / f"case_{k}" / "run.h5"
        out.parent.mkdir()
        procs = [subprocess.Popen(cli("bowl", base / "bowl.toml", "--quiet", "--out", out),
                                  env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                  text=True)
                 for _ in range(2)]
        codes = sorted(p.wait() for p in procs)
        errs = [p.stderr.read() for p in procs]
        good = codes == [0, 2] and any("another diffdem process" in e for e in errs)
        ok += good
        rows.append(codes)
    return {"tried": trials, "one_ran_one_refused": ok, "exit_codes": rows}


def _limit_files(size: int):
    def go():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write beyond it fails (EFBIG)
        resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))

    return go


def full_disk_campaign(folder: Path) -> dict:
    """A run whose files may not grow beyond a limit (the kernel refuses the write as a full
    disk would): exit 2 with one line, the last good resume file whole and readable."""
    from diffdem.io.checkpoint import load_checkpoint

    base = folder / "full"
    base.mkdir()
    (base / "bowl.toml").write_text(SMALL_BOWL)
    out = base / "run.h5"
    resume = killed_after_first_save(base / "bowl.toml", out)
    before = resume.read_bytes()
    limit = len(before) // 2  # the next save cannot be written whole
    r = subprocess.run(cli("bowl", base / "bowl.toml", "--quiet", "--out", out), env=env(),
                       capture_output=True, text=True, preexec_fn=_limit_files(limit))
    whole = resume.read_bytes() == before and load_checkpoint(resume) is not None
    partial = list(base.glob(".*.partial"))
    return {"exit": r.returncode, "message": r.stderr.strip()[-300:], "last_good_kept": whole,
            "partial_left": [p.name for p in partial],
            "ok": r.returncode == 2 and whole and not partial
            and len(r.stderr.strip().splitlines()) == 1}


def generated_inputs(examples: int) -> dict:
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n0",
                        str(ROOT / "tests" / "test_generated_input.py")],
                       env={**env(), "DIFFDEM_FAULT_EXAMPLES": str(examples)}, cwd=ROOT,
                       capture_output=True, text=True)
    lines = [ln for ln in r.stdout.splitlines() if " passed" in ln or " failed" in ln]
    tail = lines[-1].strip() if lines else (r.stdout + r.stderr)[-300:]
    tests = sum(int(w) for w, n in zip(tail.split(), tail.split()[1:], strict=False)
                if w.isdigit() and n.rstrip(",") in ("passed", "failed"))
    return {"examples_per_test": examples, "tests": tests, "exit": r.returncode,
            "summary": tail}


def write_markdown(r: dict) -> str:
    lines = heading("Faults on purpose", "faults.py", r)
    lines += ["## Killed with SIGKILL and given again", "",
              "| command | kills | exit at the end | outputs identical to an uninterrupted run |",
              "|---|---|---|---|"]
    for row in r["sigkill"]:
        if "error" in row:
            lines.append(f"| {row['case']} | - | did not run: {row['error'][-80:]} | - |")
        else:
            lines.append(f"| {row['case']} | {row['kills']} | {row['exit']} | "
                         f"{'yes' if row['identical'] else '**no**'} |")
    d, lk, fd, g = r["damaged_resume"], r["lock"], r["full_disk"], r["generated"]
    lines += ["", "## Resume files that do not belong", "",
              f"{d['tried']} damaged resume files (cut short, bytes flipped, another version): "
              f"{d['refused_exit_2']} refused with exit 2, one line, the file left in place "
              "(a checksum heads every resume file: one flipped bit is refused); "
              f"{len(d['failures'])} failures.", "",
              "## One output, two processes", "",
              f"{lk['tried']} pairs started at once on one output: {lk['one_ran_one_refused']} "
              "with one run and one refused (exit 2, naming the other process).", "",
              "## A full disk", "",
              f"A run whose files the kernel would not let grow (RLIMIT_FSIZE): exit "
              f"{fd['exit']}, last good resume file kept whole: {fd['last_good_kept']}, "
              f"partial files left: {len(fd['partial_left'])}. Message: `{fd['message']}`", "",
              "## Generated bad input", "",
              f"tests/test_generated_input.py with {g['examples_per_test']} examples per test "
              f"({g['tests']} tests): `{g['summary']}`", "",
              f"**Nothing lost: {'yes' if r['nothing_lost'] else 'NO'}** (every kill ended with "
              "the uninterrupted outputs, every damaged file refused or read whole, no half "
              "file, no traceback).", ""]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=3, help="SIGKILLs per command")
    ap.add_argument("--damaged", type=int, default=30, help="damaged resume files")
    ap.add_argument("--locks", type=int, default=3, help="pairs of processes on one output")
    ap.add_argument("--examples", type=int, default=400,
                    help="generated inputs per test of tests/test_generated_input.py")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    start = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="diffdem-faults-") as tmp:
        folder = Path(tmp)
        print("SIGKILL campaign", flush=True)
        r = {"sigkill": sigkill_campaign(folder, args.kills, rng)}
        print("damaged resume files", flush=True)
        r["damaged_resume"] = damaged_resume_campaign(folder, args.damaged, rng)
        print("locks", flush=True)
        r["lock"] = lock_campaign(folder, args.locks)
        print("full disk", flush=True)
        r["full_disk"] = full_disk_campaign(folder)
    print("generated inputs", flush=True)
    r["generated"] = generated_inputs(args.examples)
    r["nothing_lost"] = bool(
        all(row.get("identical") for row in r["sigkill"])
        and not r["damaged_resume"]["failures"]
        and r["lock"]["one_ran_one_refused"] == r["lock"]["tried"]
        and r["full_disk"]["ok"] and r["generated"]["exit"] == 0)
    r["faults_tried"] = (sum(row.get("kills", 0) for row in r["sigkill"])
                         + r["damaged_resume"]["tried"] + r["lock"]["tried"] + 1)
    saved(r, "faults_cpu", write_markdown, start)
    return 0 if r["nothing_lost"] else 1


if __name__ == "__main__":
    sys.exit(main())
