"""The drag-finishing bowl in Yade; run by benchmarks/peers/run.py, not by hand:

    OMP_NUM_THREADS=1 yade -j1 -n -x benchmarks/peers/yade_bowl.py <scene.json> <out.json>

Every number comes from scene.json (written by run.py from diffdem's scene). Writes out.json:
the rod force records (each the mean over ``record_every`` steps of the total force on the rod's
facets), the wall-clock seconds of the settle and drag phases, the final sphere positions, and
how many facet contacts each sphere touching the rod had (Yade keeps one contact per touched
facet, so a sphere over a shared edge or the cap's centre pushes more than once).

A run of hours must survive being stopped: every ``checkpoint_every`` steps the script saves
Yade's whole scene (bodies, interactions with their shear history, engines) to
``checkpoint.yade.bin.gz`` and what it has recorded so far to ``checkpoint.json`` in its working
directory, and prints its progress. Started again in the same directory with the same
scene.json it loads the checkpoint and goes on; a different scene.json starts afresh. The
checkpoint is removed once out.json is written.
"""

import hashlib
import json
import math
import os
import sys
import time

from yade import (
    Bo1_Facet_Aabb,
    Bo1_Sphere_Aabb,
    ForceResetter,
    FrictMat,
    Ig2_Facet_Sphere_ScGeom,
    Ig2_Sphere_Sphere_ScGeom,
    InsertionSortCollider,
    InteractionLoop,
    Ip2_FrictMat_FrictMat_MindlinPhys,
    Law2_ScGeom_MindlinPhys_Mindlin,
    MatchMaker,
    NewtonIntegrator,
    O,
    PyRunner,
    RotationEngine,
    utils,
)

scene_file, out_file = sys.argv[1], sys.argv[2]
with open(scene_file, "rb") as fh:
    scene_bytes = fh.read()
p = json.loads(scene_bytes)
scene_hash = hashlib.sha256(scene_bytes).hexdigest()
CHECKPOINT, CHECKPOINT_JSON = "checkpoint.yade.bin.gz", "checkpoint.json"
c, s = p["ceramic"], p["steel"]

ceramic = O.materials.append(FrictMat(young=c["E"], poisson=c["nu"], density=c["rho"],
                                      frictionAngle=math.atan(p["mu_cc"]), label="ceramic"))
steel = O.materials.append(FrictMat(young=s["E"], poisson=s["nu"],  # facets are fixed: no mass
                                    frictionAngle=math.atan(p["mu_cs"]), label="steel"))


def per_pair(cc, cs):
    """A MatchMaker giving ``cc`` for ceramic-ceramic, ``cs`` for ceramic-steel pairs."""
    return MatchMaker(matches=((ceramic, ceramic, cc), (ceramic, steel, cs), (steel, steel, cs)))


def facets(triangles):
    return O.bodies.append([utils.facet(t, material=steel, fixed=True) for t in triangles])


bowl_ids = facets(p["bowl_triangles"])
rod_ids = facets(p["rod_triangles"])
rod_set = set(rod_ids)
sphere_ids = O.bodies.append([utils.sphere(row[:3], row[3], material=ceramic)
                              for row in p["packing"]])

turn = RotationEngine(ids=rod_ids, angularVelocity=p["omega"], rotationAxis=(0, 0, 1),
                      rotateAroundZero=True, zeroPoint=(0, 0, 0), dead=True)
# es is left to default to en (Yade's rule), i.e. the same damping ratio on k_s as on k_n
O.engines = [
    ForceResetter(),
    InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Facet_Aabb()]),
    InteractionLoop(
        [Ig2_Sphere_Sphere_ScGeom(), Ig2_Facet_Sphere_ScGeom()],
        [Ip2_FrictMat_FrictMat_MindlinPhys(
            en=per_pair(p["e_cc"], p["e_cs"]),
            frictAngle=per_pair(math.atan(p["mu_cc"]), math.atan(p["mu_cs"])))],
        [Law2_ScGeom_MindlinPhys_Mindlin()]),
    turn,
    NewtonIntegrator(damping=0.0, gravity=(0, 0, -p["gravity"])),  # no global damping
    PyRunner(iterPeriod=1, initRun=True, command="record()"),
]
O.dt = p["dt"]

every = p["record_every"]
total = [0.0, 0.0, 0.0]
hook_s = [0.0]  # the time spent in record() itself: what recording costs Yade
records = []  # (time at the middle of the interval, Fx, Fy, Fz)
contacts = []  # (facet contacts, spheres) with the rod, sampled every 10th record


def rod_contacts():
    others = [i.id1 if i.id2 in rod_set else i.id2
              for b in rod_ids for i in O.interactions.withBody(b) if i.isReal]
    return len(others), len(set(others))


def record():
    """Called after every step (forces of this step, positions at its start: t = iter dt)."""
    t0 = time.perf_counter()
    for k, axis in enumerate(((1, 0, 0), (0, 1, 0), (0, 0, 1))):
        total[k] += utils.sumForces(rod_ids, axis)
    done = O.iter + 1
    if done % every == 0:
        records.append([(done - 0.5 * (every + 1)) * O.dt] + [f / every for f in total])
        total[:] = [0.0, 0.0, 0.0]
        if len(records) % 10 == 0:
            contacts.append(rod_contacts())
    hook_s[0] += time.perf_counter() - t0


def timed_run(steps):
    t0 = time.perf_counter()
    if steps > 0:
        O.run(steps, True)
    return time.perf_counter() - t0


def save_checkpoint(phase_s):
    """The scene, then what was recorded, each written whole before it replaces the last."""
    O.save(CHECKPOINT + ".tmp.bin.gz")
    os.replace(CHECKPOINT + ".tmp.bin.gz", CHECKPOINT)
    with open(CHECKPOINT_JSON + ".tmp", "w") as fh:
        json.dump({"scene_sha256": scene_hash, "iter": O.iter, "phase_s": phase_s,
                   "records": records, "contacts": contacts, "total": total,
                   "hook_s": hook_s[0]}, fh)
    os.replace(CHECKPOINT_JSON + ".tmp", CHECKPOINT_JSON)


def load_checkpoint():
    """Go on from this directory's checkpoint if it is of this scene: the phase times so far."""
    if not (os.path.isfile(CHECKPOINT_JSON) and os.path.isfile(CHECKPOINT)):
        return None
    with open(CHECKPOINT_JSON) as fh:
        ck = json.load(fh)
    if ck["scene_sha256"] != scene_hash:
        print("checkpoint of another scene.json: starting afresh", flush=True)
        return None
    O.load(CHECKPOINT)
    if O.iter != ck["iter"]:
        print(f"checkpoint files disagree (scene at step {O.iter}, records at step "
              f"{ck['iter']}): starting afresh", flush=True)
        return None
    records[:], contacts[:], total[:] = ck["records"], ck["contacts"], ck["total"]
    hook_s[0] = ck["hook_s"]
    print(f"resumed at step {O.iter} from {CHECKPOINT}", flush=True)
    return ck["phase_s"]


every_ck = int(p.get("checkpoint_every", 100000))
settle_end = p["settle_steps"]
end = p["settle_steps"] + p["drag_steps"]
phase_s = {"settle": 0.0, "drag": 0.0}
resumed = load_checkpoint()
if resumed is not None:
    phase_s = resumed
    # the loaded scene holds its own engines: the rotation engine is the one in O.engines
    turn = next(e for e in O.engines if isinstance(e, RotationEngine))
start_wall = time.perf_counter()
start_iter = O.iter
for phase, target in (("settle", settle_end), ("drag", end)):
    if phase == "drag":
        turn.dead = False
    while O.iter < target:
        phase_s[phase] += timed_run(min(every_ck, target - O.iter))
        save_checkpoint(phase_s)
        rate = (O.iter - start_iter) / (time.perf_counter() - start_wall)
        print(f"step {O.iter} of {end} ({phase}), {rate * len(sphere_ids):.3g} particle-steps/s, "
              f"{(end - O.iter) / rate / 60:.0f} min left", flush=True)

with open(out_file, "w") as fh:
    json.dump({"records": records, "settle_s": phase_s["settle"], "drag_s": phase_s["drag"],
               "steps": O.iter, "record_hook_s": hook_s[0],
               "final_positions": [list(O.bodies[i].state.pos) for i in sphere_ids],
               "rod_contacts": contacts, "resumed": resumed is not None}, fh)
for name in (CHECKPOINT, CHECKPOINT_JSON):
    os.remove(name)
