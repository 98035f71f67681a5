"""The drag-finishing bowl in Yade; run by benchmarks/peers/run.py, not by hand:

    OMP_NUM_THREADS=1 yade -j1 -n -x benchmarks/peers/yade_bowl.py <scene.json> <out.json>

Every number comes from scene.json (written by run.py from diffdem's scene). Writes out.json:
the rod force records (each the mean over ``record_every`` steps of the total force on the rod's
facets), the wall-clock seconds of the settle and drag phases, the final sphere positions, and
how many facet contacts each sphere touching the rod had (Yade keeps one contact per touched
facet, so a sphere over a shared edge or the cap's centre pushes more than once).
"""

import json
import math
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
with open(scene_file) as fh:
    p = json.load(fh)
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


settle_s = timed_run(p["settle_steps"])
turn.dead = False
drag_s = timed_run(p["drag_steps"])

with open(out_file, "w") as fh:
    json.dump({"records": records, "settle_s": settle_s, "drag_s": drag_s, "steps": O.iter,
               "record_hook_s": hook_s[0],
               "final_positions": [list(O.bodies[i].state.pos) for i in sphere_ids],
               "rod_contacts": contacts}, fh)
