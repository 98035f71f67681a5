"""What a scene's run writes, for any scene: HDF5 (series, parameters, provenance, final
state), JSON, PNG (a series over time with its window and mean; the interaction network) and
VTK (particles, contact network, walls) for ParaView. Every file appears whole or not at all
(written under a temporary name, then renamed: :mod:`diffdem.io._atomic`)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from diffdem.io._atomic import replacing


def write_json(path: Path, obj) -> Path:
    """``obj`` as indented JSON at ``path`` (whole or not at all)."""
    with replacing(path) as tmp:
        Path(tmp).write_text(json.dumps(obj, indent=2) + "\n")
    return Path(path)


def write_h5(path: Path, scene, res: dict, summary: dict, series: dict,
             surface: dict | None = None) -> Path:
    """HDF5: the series (group ``scene.series_group``) with the lab-frame force of each wall
    ``scene.lab_forces`` names, the scene's parameters (attributes of ``parameters``), the
    final state, the summary and the provenance (file attributes, JSON); a surface map's
    arrays (group ``surface``, :func:`diffdem.surface_maps.h5_arrays`)."""
    from diffdem.io.hdf5 import write_hdf5
    from diffdem.provenance import provenance

    data = {k: np.asarray(v) for k, v in series.items()}
    for name, wall in scene.lab_forces.items():
        data[name] = res["records"].wall_force_mean[..., wall, :]
    final = {"position_m": np.asarray(res["state"].position),  # (replicas,) N, 3
             "velocity_m_s": np.asarray(res["state"].velocity), "radius_m": res["r"]}
    groups = {scene.series_group: data, "parameters": {}, "final_state": final}
    group_attrs = {"parameters": scene.parameters}
    if surface is not None:
        from diffdem.surface_maps import h5_arrays, patches_json

        groups["surface"] = h5_arrays(scene.tally, surface, res["tally"])
        group_attrs["surface"] = {"patches_json": patches_json(scene.tally)}
    return write_hdf5(path, groups, group_attrs=group_attrs,
                      attrs={"summary_json": json.dumps(summary),
                             "provenance_json": json.dumps(provenance(), default=str)})


def network(snap):
    """(points (M, 3), segments (C + K, 2) into them, normal force (C + K,), wall (C + K,):
    -1 for a sphere-sphere contact, else the wall's index) of a snapshot's contacts."""
    n = len(snap.force)
    points = np.concatenate([snap.position, snap.wall_point])
    seg = np.concatenate([np.column_stack([snap.pair_i, snap.pair_j]),
                          np.column_stack([snap.wall_sphere,
                                           n + np.arange(len(snap.wall_sphere))])]).astype(int)
    force = np.concatenate([snap.normal_force, snap.wall_normal_force])
    wall = np.concatenate([np.full(len(snap.pair_i), -1), snap.wall_index])
    return points, seg, force, wall


def write_vtk_frame(directory: Path, index: int, run1, params, scene):
    """One frame of the VTK series (replica 0): particles_NNNN.vtu (radius, velocity, spin,
    contact force, contact number), network_NNNN.vtu (a line per contact: sphere to sphere,
    or sphere to its contact point on a wall; normal force and the wall, -1 for none), each
    moving surface of the scene as NAME_NNNN.vtu at its pose, each fixed one as NAME.vtu once."""
    from diffdem import snapshot
    from diffdem.io import vtk

    snap = snapshot.contacts(run1, params)
    s = run1.state
    vtk.write_particles(directory / f"particles_{index:04d}.vtu", snap.position,
                        np.asarray(params.radius),
                        {"velocity_m_s": np.asarray(s.velocity), "spin_rad_s": np.asarray(s.spin),
                         "contact_force_N": snap.force, "contacts": snap.contacts})
    points, seg, force, wall = network(snap)
    vtk.write_network(directory / f"network_{index:04d}.vtu", points, seg[:, 0], seg[:, 1],
                      {"normal_force_N": force, "wall": wall})
    if scene.surfaces is None:
        return
    for name, corners in scene.surfaces(snap.time).items():
        if name in scene.moving_surfaces:
            vtk.write_surface(directory / f"{name}_{index:04d}.vtu", corners)
        elif not (directory / f"{name}.vtu").is_file():
            vtk.write_surface(directory / f"{name}.vtu", corners)


def plot_network(path: Path, run1, params, scene):
    """PNG of the interaction network at ``run1``'s state, drawn as the paper's Fig. 4b-c
    (Uhlmann et al. 2015): every contact (sphere-sphere, and sphere-wall to the contact point)
    a line coloured from green (no force) to red (the largest normal force) and as wide as its
    force, in the scene's two views, with the walls' outline (``scene.outline``)."""
    import matplotlib

    from diffdem import snapshot

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    snap = snapshot.contacts(run1, params)
    points, seg, f, wall = network(snap)
    f = np.clip(f, 0.0, None)
    top = float(f.max()) if f.size and f.max() > 0 else 1.0
    order = np.argsort(f)  # the strongest chains drawn last, on top
    lines, f = points[seg[order]], f[order]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6), gridspec_kw={"width_ratios": [1, 1.25]})
    cmap = plt.get_cmap("RdYlGn_r")
    names = "xyz"
    for ax, (a, b, title) in zip(axes, scene.views, strict=True):
        ax.add_collection(LineCollection(1e3 * lines[:, :, [a, b]],
                                         linewidths=0.2 + 3.0 * f / top, colors=cmap(f / top)))
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=9)
        ax.set(xlabel=f"{names[a]} (mm)", ylabel=f"{names[b]} (mm)")
        ax.autoscale_view()
    if scene.outline is not None:
        scene.outline(axes, snap)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, top))
    fig.colorbar(sm, ax=axes, shrink=0.8, label="normal force of the contact (N)")
    n_walls = int((wall >= 0).sum())
    fig.suptitle(f"interaction network at t = {snap.time:.4f} s: {len(f) - n_walls} "
                 f"sphere-sphere and {n_walls} sphere-wall contacts", fontsize=10)
    fig.savefig(path, dpi=130, format="png")
    plt.close(fig)


def plot_series(path: Path, series: dict, summary: dict, name: str, unit: str,
                references=(), label: str | None = None):
    """PNG of the series ``name`` (every replica) over time with the averaging window, its
    mean and standard error, and ``references`` ((label, value, standard deviation or None):
    a band, or a dashed line)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    label = label or name
    fig, ax = plt.subplots(figsize=(8, 4))
    t = series["time_s"]
    ys = np.atleast_2d(series[f"{name}_{unit}"])
    for k, y in enumerate(ys):
        ax.plot(t, y, lw=0.4, color="0.6", alpha=1.0 if len(ys) == 1 else 0.5,
                label=None if k else f"{label} (records)" + (
                    f", {len(ys)} replicas" if len(ys) > 1 else ""))
    lo, hi = summary["window_s"]
    ax.axvspan(lo, hi, color="C0", alpha=0.06, label="averaging window")
    mean, sem = summary[f"{name}_mean_{unit}"], summary[f"{name}_sem_{unit}"]
    ax.axhline(mean, color="C0", label=f"diffdem mean {mean:.2f} ± {sem:.2f} {unit}")
    for k, (what, value, sd) in enumerate(references):
        if sd is None:
            ax.axhline(value, color=f"C{2 + k}", ls="--", label=f"{what} {value} {unit}")
        else:
            ax.axhspan(value - sd, value + sd, color=f"C{3 + k}", alpha=0.12,
                       label=f"{what} {value} ± {sd} {unit}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"{label} ({unit})")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120, format="png")
    plt.close(fig)


def write_run(out: Path, scene, res: dict, summary: dict, series: dict,
              surface: dict | None = None) -> list[str]:
    """FILE.h5 (:func:`write_h5`), FILE.png (the first summarised series over time) and
    FILE_network.png (replica 0's interaction network at the end); with a ``surface`` map
    (:func:`diffdem.surface_maps.maps`) FILE_surface.vtu (the workpiece's patches with every
    statistic as cell data, where the workpiece stands when the drag starts),
    FILE_surface.png (heat maps) and FILE_impacts.png (the impact spectrum); returns their
    paths."""
    from diffdem.observables import replica

    write_h5(out, scene, res, summary, series, surface)
    name, unit = scene.summarised[0]
    with replacing(out.with_suffix(".png")) as tmp:
        plot_series(tmp, series, summary, name, unit, scene.references.get(name, ()))
    net = out.with_name(out.stem + "_network.png")
    with replacing(net) as tmp:
        plot_network(tmp, replica(res, 0)["run"], res["params"], scene)
    written = [str(out), str(out.with_suffix(".png")), str(net)]
    if surface is not None:
        from diffdem import surface_maps as sm

        probe = summary.get("surface", {}).get("probe")
        written += [str(sm.write_vtk(out.with_name(out.stem + "_surface.vtu"), scene.tally,
                                     surface)),
                    str(sm.plot_maps(out.with_name(out.stem + "_surface.png"), scene.tally,
                                     surface)),
                    str(sm.plot_spectrum(out.with_name(out.stem + "_impacts.png"), scene.tally,
                                         surface, probe))]
    return written


def speed(res: dict) -> float | None:
    """Particle-steps per second of wall time over the whole run (None when unknown)."""
    wall = res["wall_s"]
    if not math.isfinite(wall) or not wall:
        return None
    return res["replicas"] * len(res["r"]) * res["steps"] / wall
