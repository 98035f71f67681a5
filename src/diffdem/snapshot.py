"""What a state of a run looks like: the contact force on every sphere, its contact number and
the interaction network (for pictures and VTK files; host side, not differentiated).

:func:`contacts` evaluates the contact law once at the Run's state, on its own lists (the same
forces the next step would use). The network holds every contact with its normal force
(compression positive): each overlapping sphere-sphere pair, between the two centres, and each
sphere-wall contact, from the centre to the contact point on the wall (a mesh wall's facets
that push a sphere together count once, as in the force law). The contact number of a sphere
counts both kinds.
"""

from __future__ import annotations

from functools import cache
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffdem import integrate
from diffdem import neighbors as nb
from diffdem.forces import wall_forces
from diffdem.walls import listed_contacts


class Contacts(NamedTuple):
    time: float
    position: np.ndarray  # (N, 3) the sphere centres, m
    force: np.ndarray  # (N, 3) total contact force on each sphere, N
    contacts: np.ndarray  # (N,) contact number: spheres and wall contacts
    pair_i: np.ndarray  # (C,) sphere-sphere contacts: the overlapping pairs
    pair_j: np.ndarray
    normal_force: np.ndarray  # (C,) N, compression > 0
    wall_sphere: np.ndarray  # (K,) sphere-wall contacts: the sphere,
    wall_index: np.ndarray  # (K,) the wall,
    wall_point: np.ndarray  # (K, 3) the contact point on the wall, m
    wall_normal_force: np.ndarray  # (K,) N, compression > 0


@cache
def _evaluate(model):
    def run(state, params, layout):
        f = integrate.compute_forces(state, params, layout, model)
        bodies = integrate.bodies_of(state, params, layout, model)
        tables = integrate.material_tables(params, model)
        walls = []
        n = state.position.shape[0]
        for k, wall in enumerate(params.walls):
            pairs = layout.wall_pairs[k] if layout.wall_pairs else None
            if pairs is None:
                particle = jnp.arange(n)
                wc = wall.contact(state.position, params.radius, state.time)
                spring = state.wall_spring[k]
            else:
                particle = pairs[0]
                spring = state.listed_spring[k]
                wc, _ = listed_contacts(wall, state.position, params.radius, pairs[0],
                                        pairs[1], state.time, spring)
            wf = wall_forces(bodies, tables, wall, layout.wall_material[k], pairs, spring,
                             state.time, model)
            normal = jnp.sum(wf.force * wc.normal, axis=1)
            point = state.position[particle] - (params.radius[particle]
                                                - 0.5 * wc.delta)[:, None] * wc.normal
            walls.append((particle, wc.delta, normal, point))
        return f.force, f.pair_normal, walls

    return jax.jit(run)


def contacts(run, params) -> Contacts:
    """The contacts of one (unbatched) Run at its state."""
    state = run.state
    force, pair_normal, walls = _evaluate(run.spec.model)(
        state, params, nb.layout_with(run.layout, run.nbrs))
    x = np.asarray(state.position)
    n = len(x)
    r = np.asarray(params.radius, float) * np.ones(n)
    i, j = np.asarray(run.nbrs.pair_i), np.asarray(run.nbrs.pair_j)
    touching = (i != j) & (np.linalg.norm(x[i] - x[j], axis=1) < r[i] + r[j])
    i, j = i[touching], j[touching]
    count = np.bincount(i, minlength=n) + np.bincount(j, minlength=n)
    sphere, index, point, normal = [], [], [], []
    for k, (p, delta, fn, q) in enumerate(walls):
        hit = np.asarray(delta) > 0
        sphere.append(np.asarray(p)[hit])
        index.append(np.full(int(hit.sum()), k))
        point.append(np.asarray(q)[hit])
        normal.append(np.asarray(fn)[hit])
    sphere = np.concatenate(sphere) if sphere else np.zeros(0, int)
    count += np.bincount(sphere, minlength=n)
    return Contacts(float(np.asarray(state.time)), x, np.asarray(force), count, i, j,
                    np.asarray(pair_normal)[touching], sphere,
                    np.concatenate(index) if index else np.zeros(0, int),
                    np.concatenate(point) if point else np.zeros((0, 3)),
                    np.concatenate(normal) if normal else np.zeros(0))
