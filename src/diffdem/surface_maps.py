"""Contact intensities per patch of a workpiece, from a run's tally (:mod:`diffdem.surface`):
rates and stresses per area with their standard errors, the totals, a virtual probe, and the
files (VTK surface with cell data, heat map, impact spectrum, HDF5 arrays).

Every statistic is a ratio of two sums over the averaging window, a quantity's and the
window's time (or, for a mean per impact, the impacts'). Its standard error comes from the
chunks' sums (a chunk is the driver's unit, 5 ms of the bowl): the residuals ``x_c - R t_c``
of the chunks, block-averaged (:func:`diffdem.statistics.block_sems`), which is the error of
a ratio of correlated sums; replicas are pooled as :func:`diffdem.statistics.pool` pools means
(the window-weighted mean, the larger of the combined block errors and the replicas' scatter).
Fewer than 16 chunks in the window give no error (NaN), and every map says whether each
error had levelled off.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from diffdem.statistics import block_sems
from diffdem.surface import HISTOGRAMS, QUANTITIES, Q

#: name -> (numerator, denominator: "time" or a quantity, per area, unit): the per-patch
#: statistics of a map
STATISTICS = {
    "contacts": ("contact_time", "time", False, "–"),
    "occupancy": ("occupied_time", "time", False, "–"),
    "force_along_N": ("impulse_along", "time", False, "N"),
    "force_radial_N": ("impulse_radial", "time", False, "N"),
    "force_z_N": ("impulse_z", "time", False, "N"),
    "normal_stress_Pa": ("normal_impulse", "time", True, "Pa"),
    "tangential_stress_Pa": ("tangential_impulse", "time", True, "Pa"),
    "impact_rate_per_m2_s": ("impacts", "time", True, "1/(m² s)"),
    "touch_rate_per_m2_s": ("touches", "time", True, "1/(m² s)"),
    "mean_impact_speed_m_s": ("impact_speed", "impacts", False, "m/s"),
    "impact_power_W_m2": ("impact_energy", "time", True, "W/m²"),
    "normal_dissipation_W_m2": ("normal_work", "time", True, "W/m²"),
    "normal_loading_W_m2": ("normal_loading_work", "time", True, "W/m²"),
    "tangential_dissipation_W_m2": ("tangential_dissipation", "time", True, "W/m²"),
    "preston_rate_Pa_m_s": ("preston", "time", True, "Pa m/s"),
}
#: rates per area and their integrals over one replica's window, per area: the Preston
#: integral (Pa m; a wear coefficient in 1/Pa times it is the depth removed) and the energies
INTEGRALS = {"preston_rate_Pa_m_s": "preston_Pa_m", "impact_power_W_m2": "impact_energy_J_m2",
             "normal_dissipation_W_m2": "normal_dissipation_J_m2",
             "tangential_dissipation_W_m2": "tangential_dissipation_J_m2"}
#: chunks a window must hold for an error (block averaging needs blocks of several chunks)
MIN_CHUNKS = 16


def _increments(cumulative):
    """Per-chunk sums from cumulative ones (C, ...)."""
    c = np.asarray(cumulative, float)
    return np.diff(np.concatenate([np.zeros_like(c[:1]), c]), axis=0)


def _ratio(num, den):
    """(ratio, standard error, levelled off) of the sums of ``num`` and ``den`` (C, ...) over
    their chunks; only chunks with a denominator count. No denominator (a mean per impact on
    a patch no impact reached): NaN, not a number with no error."""
    total_n, total_d = num.sum(0), den.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(total_d > 0, total_n / np.where(total_d > 0, total_d, 1.0), np.nan)
    used = np.any(den > 0, axis=tuple(range(1, den.ndim))) if den.ndim > 1 else den > 0
    n, d = num[used], den[used]
    if len(n) < MIN_CHUNKS:
        return r, np.full(np.shape(r), np.nan), np.zeros(np.shape(r), bool)
    mean_d = np.where(d.mean(0) > 0, d.mean(0), 1.0)
    resid = (n - np.nan_to_num(r) * d) / mean_d
    sem, _, converged = block_sems(resid)
    return r, np.where(total_d > 0, sem, np.nan), converged | (total_d <= 0)


def _pooled(values, sems, weights):
    """Replicas (leading axis) pooled: weighted mean (``weights`` (B,) or of ``values``'
    shape: each replica's window or impacts) and the larger of the combined errors and the
    scatter (:func:`diffdem.statistics.pool`, patch by patch); a replica without a value
    (NaN: nothing to average) weighs nothing, and where none has one the result is NaN."""
    w = np.asarray(weights, float)
    w = w.reshape(w.shape + (1,) * (values.ndim - w.ndim))
    w = np.where(np.isfinite(values), w, 0.0)
    v, e = np.nan_to_num(values), np.nan_to_num(sems, nan=0.0)
    total = w.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(total > 0, (w * v).sum(0) / total, np.nan)
        block = np.where(total > 0, np.sqrt(((w * e) ** 2).sum(0)) / total, np.nan)
        block = np.where(np.any((w > 0) & ~np.isfinite(sems), 0), np.nan, block)
        if values.shape[0] == 1:
            return mean, block
        used = (w > 0).sum(0)
        scatter = np.sqrt((w * (v - np.nan_to_num(mean)) ** 2).sum(0)
                          / (np.maximum(used - 1, 1) * total))
    return mean, np.where(used > 1, np.maximum(block, scatter), block)


def maps(patches, tally: dict, replicas: int = 1) -> dict:
    """Per-patch statistics (:data:`STATISTICS`, (P,) each, with ``NAME_sem`` and
    ``NAME_converged``) of a run's ``tally`` (:func:`diffdem.driver.run`'s ``res["tally"]``),
    the window's time ``window_s``, the impact histograms summed over the patches' replicas
    ``hist`` (P, H, B) with ``edges`` (H, B + 1), and the patches' ``areas_m2``."""
    time, sums = _batched(tally, replicas)
    area = patches.areas()
    out = {"areas_m2": area, "window_s": float(time[-1].sum()),
           "window_per_replica_s": time[-1].tolist()}
    out.update(_statistics(time, sums, area))
    # the Preston integral over the window, per area (Pa m): a wear coefficient (1/Pa) times
    # it is the depth removed
    per_replica = out["window_s"] / time.shape[1]
    for rate, integral in INTEGRALS.items():
        out[integral] = out[rate] * per_replica
        out[f"{integral}_sem"] = out[f"{rate}_sem"] * per_replica
    hist = np.asarray(tally["hist"], float)
    out["hist"] = hist.sum(0) if replicas > 1 else hist
    out["edges"] = np.stack([np.asarray(b.edges()) for b in patches.bins])
    return out


def _batched(tally: dict, replicas: int):
    """(time (C, B), sums (C, B, P, K)) of a tally, one replica given a replica axis."""
    time = np.asarray(tally["time"], float)
    sums = np.asarray(tally["sums"], float)
    if replicas == 1:
        time, sums = time[:, None], sums[:, None]
    return time, sums


def _statistics(time, sums, area) -> dict:
    """Every statistic of :data:`STATISTICS` per patch of ``sums`` (C, B, P, K) cumulative,
    ``time`` (C, B), with its error and whether it levelled off (``area`` (P,) m^2)."""
    dt, ds = _increments(time), _increments(sums)  # (C, B), (C, B, P, K)
    out = {}
    for name, (num, den, per_area, _) in STATISTICS.items():
        values, errors, levelled = [], [], []
        for b in range(time.shape[1]):
            n = ds[:, b, :, Q[num]]
            d = (np.broadcast_to(dt[:, b, None], n.shape) if den == "time"
                 else ds[:, b, :, Q[den]])
            r, se, ok = _ratio(n, d)
            values.append(r / area if per_area else r)
            errors.append(se / area if per_area else se)
            levelled.append(ok)
        weights = (time[-1] if den == "time" else  # per impacts: each replica's, per patch
                   sums[-1][..., Q[den]])
        mean, sem = _pooled(np.stack(values), np.stack(errors), weights)
        out[name], out[f"{name}_sem"] = mean, sem
        out[f"{name}_converged"] = np.all(np.stack(levelled), 0)
    return out


#: the totals of a map: statistic -> the JSON key of its sum over the patches
TOTALS = {"force_along_N": "force_along_N", "force_radial_N": "force_radial_N",
          "force_z_N": "force_z_N", "contacts": "contacts",
          "impact_rate_per_m2_s": "impacts_per_s", "touch_rate_per_m2_s": "touches_per_s",
          "mean_impact_speed_m_s": "mean_impact_speed_m_s",
          "impact_power_W_m2": "impact_power_W", "normal_dissipation_W_m2": "normal_dissipation_W",
          "tangential_dissipation_W_m2": "tangential_dissipation_W",
          "preston_rate_Pa_m_s": "preston_rate_N_m_s"}


def totals(patches, m: dict, tally: dict, replicas: int = 1) -> dict:
    """JSON totals of a map, for the whole wall, its side and its cap: the force on the wall
    (N, the wall's frame: the patches' sum is the mean force its records give), the mean
    contact number, impacts and contacts begun per second and the impacts' mean normal speed,
    powers (W), the Preston rate (N m / s over the area). Each with its standard error, that
    of the patches merged into one before the ratio (patches correlate: their errors do not
    add in quadrature); None where the window held too few chunks."""
    time, sums = _batched(tally, replicas)
    side = patches.side_mask()
    out = {"window_s": m["window_s"], "patches": patches.count, "side_patches": int(side.sum())}
    levelled = True
    for part, where in (("", slice(None)), ("_side", side), ("_cap", ~side)):
        one = _statistics(time, sums[..., where, :].sum(-2, keepdims=True), np.ones(1))
        for name, key in TOTALS.items():  # None: no error (too few chunks), no value (no
            value, err = float(one[name][0]), float(one[f"{name}_sem"][0])  # impact to average)
            out[f"{key}{part}"] = value if math.isfinite(value) else None
            out[f"{key}{part}_sem"] = err if math.isfinite(err) else None
        levelled &= bool(one["normal_stress_Pa_converged"][0])
    out["errors_levelled_off"] = levelled
    out["patch_errors_levelled_off"] = bool(np.all(m["normal_stress_Pa_converged"]))
    return out


def probe(patches, m: dict, angle_deg: float, height: float, radius: float) -> dict:
    """The virtual probe: the side patches whose centres lie within ``radius`` (m, along the
    surface) of (``angle_deg``, ``height``): the impacts' normal-speed distribution there (the
    measurement a laser probe on the workpiece would make), their rate per area and mean."""
    angle, z = patches.centres()
    arc = patches.radius * np.angle(np.exp(1j * np.radians(angle - angle_deg)))  # +-pi R
    far = np.where(patches.side_mask(), np.hypot(arc, z - height), np.inf)
    near = far <= radius
    if not near.any():  # a probe smaller than a patch reads the patch it stands on
        near[np.argmin(far)] = True
    idx = np.flatnonzero(near)
    counts = m["hist"][idx, HISTOGRAMS.index("normal_speed")].sum(0)
    edges = m["edges"][HISTOGRAMS.index("normal_speed")]
    area = float(m["areas_m2"][idx].sum())
    n = float(counts.sum())
    mid = 0.5 * (edges[1:] + edges[:-1])
    return {"angle_deg": angle_deg, "height_m": height, "radius_m": radius,
            "patches": idx.tolist(), "area_m2": area, "impacts": n,
            "impact_rate_per_m2_s": n / (area * m["window_s"]) if m["window_s"] > 0 else 0.0,
            "mean_normal_speed_m_s": float((counts * mid).sum() / n) if n else None,
            "normal_speed_edges_m_s": edges.tolist(), "normal_speed_counts": counts.tolist()}


def unrolled(patches, values) -> np.ndarray:
    """The side patches' (P,) values as an (heights, angles) image, height up."""
    return np.asarray(values)[:patches.side_count].reshape(patches.angles, patches.heights).T


#: what the heat maps show
SHOWN = (("normal_stress_Pa", "mean normal stress (Pa)"),
         ("impact_rate_per_m2_s", "impacts per m² per s"),
         ("preston_Pa_m", "Preston integral F_n |v_t| per area (Pa m)"))


def plot_maps(path: Path, patches, m: dict, title: str = "") -> Path:
    """The unrolled angle-height heat maps of the side (normal stress, impact rate, Preston
    integral) and the cap's normal stress by angle and ring, one PNG (a facet map: each
    triangle at its centre's angle and height)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    if patches.facets:
        return _plot_facets(path, patches, m, title)
    shown = SHOWN
    fig, axes = plt.subplots(1, len(shown) + 1, figsize=(4.2 * (len(shown) + 1), 4.4))
    # the front in the middle: columns from -180 deg (the side towards the bowl's centre) to
    # +180 deg, through +90 deg (towards the bowl's wall)
    half = patches.angles // 2
    ext = (-360.0 * half / patches.angles, 360.0 * (patches.angles - half) / patches.angles,
           1e3 * patches.bottom, 1e3 * patches.top)
    # up to the highest patch any contact reached (and one more): the buried part of the rod
    touched = np.flatnonzero(unrolled(patches, m["contacts"]).max(axis=1) > 0)
    dh = 1e3 * (patches.top - patches.bottom) / patches.heights
    top = ext[3] if not len(touched) else min(ext[3], ext[2] + dh * (touched[-1] + 2))
    for ax, (name, label) in zip(axes, shown, strict=False):
        im = ax.imshow(np.roll(unrolled(patches, m[name]), half, axis=1), origin="lower",
                       aspect="auto", extent=ext, cmap="viridis", interpolation="nearest")
        fig.colorbar(im, ax=ax, shrink=0.8)
        ax.set(title=label, xlabel="angle from the direction of motion (deg)",
               ylabel="height (mm)", ylim=(ext[2], top))
        ax.set_xticks([-180, -90, 0, 90, 180])
    ax = axes[-1]
    cap = np.asarray(m["normal_stress_Pa"])[patches.side_count:].reshape(patches.angles,
                                                                         patches.rings)
    theta = np.radians(np.linspace(0.0, 360.0, patches.angles + 1))
    rings = 1e3 * patches.ring_edges()
    ax.remove()
    ax = fig.add_subplot(1, len(shown) + 1, len(shown) + 1, projection="polar")
    ax.set_theta_zero_location("N")
    ax.set_theta_direction(-1)  # clockwise from the front, seen from above: outward at 90
    im = ax.pcolormesh(theta, rings, cap.T, cmap="viridis")
    fig.colorbar(im, ax=ax, shrink=0.8)
    ax.set_title("cap, seen from above: normal stress (Pa)")
    fig.suptitle(title or "contact intensities on the rod over the window (front: 0 deg, "
                 "towards the bowl's wall: +90 deg, towards its centre: -90 deg)")
    return _saved(fig, path)


def _saved(fig, path: Path) -> Path:
    """``fig`` laid out and written to ``path`` as PNG (whole or not at all), then closed."""
    import matplotlib.pyplot as plt

    from diffdem.io._atomic import replacing

    fig.tight_layout()
    with replacing(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return Path(path)


def _plot_facets(path: Path, patches, m: dict, title: str) -> Path:
    import matplotlib.pyplot as plt


    angle, z = patches.centres()
    angle = (angle + 180.0) % 360.0 - 180.0
    side = patches.side_mask()
    fig, axes = plt.subplots(1, len(SHOWN), figsize=(4.6 * len(SHOWN), 4.4))
    for ax, (name, label) in zip(axes, SHOWN, strict=True):
        for where, marker, what in ((side, "s", "side"), (~side, "v", "cap")):
            sc = ax.scatter(angle[where], 1e3 * z[where], c=np.asarray(m[name])[where],
                            marker=marker, s=30, cmap="viridis", label=what,
                            vmin=0.0, vmax=max(float(np.max(m[name])), 1e-300))
        fig.colorbar(sc, ax=ax, shrink=0.8)
        ax.set(title=label, xlabel="angle of the triangle's centre (deg)",
               ylabel="its height (mm)", xlim=(-180, 180))
        ax.legend(fontsize=7)
    fig.suptitle(title or "contact intensities on the workpiece's triangles over the window "
                 "(front: 0 deg, towards the bowl's wall: +90 deg)")
    return _saved(fig, path)


def plot_spectrum(path: Path, patches, m: dict, probe_result: dict | None = None) -> Path:
    """The cumulative impact-energy spectrum (impacts per second with energy above E) of the
    side, the cap and the whole rod, and the impacts' normal-speed distribution (the whole rod
    and the virtual probe), one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    k = HISTOGRAMS.index("energy")
    edges = m["edges"][k]
    side = patches.side_mask()
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    per_s = 1.0 / max(m["window_s"], 1e-300)
    for where, label in ((slice(None), "whole rod"), (side, "side"), (~side, "cap")):
        counts = m["hist"][where, k].sum(0)
        above = counts[::-1].cumsum()[::-1] * per_s
        a.step(edges[:-1], above, where="post", label=label)
    a.set(xscale="log", yscale="log", xlabel="impact energy 1/2 m v_n² (J)",
          ylabel="impacts per second above", title="cumulative impact-energy spectrum")
    a.legend()
    k = HISTOGRAMS.index("normal_speed")
    e = m["edges"][k]
    mid, width = 0.5 * (e[1:] + e[:-1]), np.diff(e)
    whole = m["hist"][:, k].sum(0)
    b.step(mid, whole / max(whole.sum(), 1) / width, where="mid", label="whole rod")
    if probe_result is not None and probe_result["impacts"]:
        c = np.asarray(probe_result["normal_speed_counts"])
        b.step(mid, c / c.sum() / width, where="mid",
               label=f"probe at {probe_result['angle_deg']:g} deg, "
               f"{1e3 * probe_result['height_m']:g} mm ({probe_result['impacts']:.0f} impacts)")
    b.set(xlabel="normal speed at first touch (m/s)", ylabel="probability density (s/m)",
          title="impact speeds")
    b.legend()
    return _saved(fig, path)


def write_vtk(path: Path, patches, m: dict, pose=None) -> Path:
    """The patches as polygons (body frame, or moved by ``pose`` = (R, c)) with every
    statistic and its error as cell data: ParaView's surface of the workpiece."""
    from diffdem.io.vtk import write_polygons

    polys = patches.polygons()
    if pose is not None:
        rot, c = (np.asarray(a) for a in pose)
        polys = [p @ rot.T + c for p in polys]
    data = {"area_m2": m["areas_m2"]}
    for name in STATISTICS:
        data[name], data[f"{name}_sem"] = m[name], m[f"{name}_sem"]
    for name in INTEGRALS.values():
        data[name] = m[name]
    return write_polygons(path, polys, data)


def h5_arrays(patches, m: dict, tally: dict | None = None) -> dict:
    """The map's arrays for the HDF5 group ``surface``, and the run's ``tally`` as it came
    (``tally_time`` (C,) s and ``tally_sums`` (C, P, Q) cumulative after every chunk, a replica
    axis after C; ``tally_hist``): :func:`read` turns them back into a map, at these patches or
    coarser ones (:func:`coarsened`)."""
    angle, z = patches.centres()
    out = {"areas_m2": m["areas_m2"], "hist": m["hist"], "hist_edges": m["edges"],
           "patch_angle_deg": angle, "patch_height_m": z, "side": patches.side_mask()}
    if patches.facets:
        out["triangles_m"] = patches.triangles()
    else:
        out.update({"angle_centres_deg": patches.angle_centres(),
                    "height_centres_m": patches.height_centres(),
                    "ring_edges_m": patches.ring_edges()})
    for name in STATISTICS:
        out[name], out[f"{name}_sem"] = m[name], m[f"{name}_sem"]
    for name in INTEGRALS.values():
        out[name], out[f"{name}_sem"] = m[name], m[f"{name}_sem"]
    if tally is not None:
        out.update({f"tally_{k}": np.asarray(v) for k, v in tally.items()})
    return out


def patches_json(patches) -> str:
    """The patches' definition as JSON (the HDF5 group's attribute; :func:`read`)."""
    import dataclasses
    import json

    d = dataclasses.asdict(patches)
    d["bins"] = [list(b) for b in patches.bins]
    return json.dumps(d)


def read(path) -> tuple:
    """(patches, tally, replicas) from a ``diffdem bowl --surface-map --out`` HDF5 file."""
    import json

    import h5py

    from diffdem.surface import Bins, Patches

    with h5py.File(path) as fh:
        g = fh["surface"]
        d = json.loads(g.attrs["patches_json"])
        tally = {k: np.asarray(g[f"tally_{k}"]) for k in ("time", "sums", "hist")}
    d["bins"] = tuple(Bins(*b) for b in d["bins"])
    d["center"], d["forward"], d["probe"] = (tuple(d[k]) for k in ("center", "forward",
                                                                   "probe"))
    replicas = 1 if tally["time"].ndim == 1 else tally["time"].shape[1]
    return Patches(**d), tally, replicas


def grouped(patches, tally: dict, labels, replicas: int = 1) -> dict:
    """The statistics (:data:`STATISTICS`, with errors) of groups of patches: ``labels`` (P,)
    int gives each patch its group (0 ... G - 1, -1: left out); a group's sums are its
    patches' before the ratio, per area its patches' area (a facet map's triangles by angle,
    say)."""
    labels = np.asarray(labels)
    g = int(labels.max()) + 1
    onehot = (labels[:, None] == np.arange(g)[None, :]).astype(float)  # (P, G)
    time, sums = _batched(tally, replicas)
    merged = np.einsum("cbpk,pg->cbgk", sums, onehot)
    return _statistics(time, merged, patches.areas() @ onehot)


def coarsened(patches, tally: dict, angles: int = 1, heights: int = 1, rings: int = 1):
    """(patches, tally) with ``angles`` x ``heights`` neighbouring side patches, and
    ``angles`` x ``rings`` cap patches, merged into one (each must divide its count): the
    sums and histograms are additive, so the coarser map is what a run with the coarser
    patches tallies (to rounding: the sums are added in another order)."""
    from dataclasses import replace

    if patches.facets:
        raise ValueError("a facet map's triangles are not merged here (they are its patches)")
    for n, k, what in ((patches.angles, angles, "angle bins"),
                       (patches.heights, heights, "height bins"),
                       (patches.rings, rings, "cap rings")):
        if n % k:
            raise ValueError(f"{n} {what} do not merge by {k}")
    coarse = replace(patches, angles=patches.angles // angles,
                     heights=patches.heights // heights, rings=patches.rings // rings)

    def merge(a):  # (..., P, X) -> (..., P', X)
        lead, tail = a.shape[:-2], a.shape[-1:]
        side = a[..., :patches.side_count, :].reshape(
            lead + (coarse.angles, angles, coarse.heights, heights) + tail).sum(
            axis=(len(lead) + 1, len(lead) + 3))
        cap = a[..., patches.side_count:, :].reshape(
            lead + (coarse.angles, angles, coarse.rings, rings) + tail).sum(
            axis=(len(lead) + 1, len(lead) + 3))
        return np.concatenate([side.reshape(lead + (-1,) + tail),
                               cap.reshape(lead + (-1,) + tail)], axis=-2)

    hist = np.asarray(tally["hist"])
    shape = hist.shape
    merged = merge(hist.reshape(shape[:-2] + (-1,))).reshape(
        shape[:-3] + (coarse.count,) + shape[-2:])
    return coarse, {"time": tally["time"], "sums": merge(np.asarray(tally["sums"])),
                    "hist": merged}


def profile(patches, m: dict) -> dict:
    """Where the rod is hit, in numbers: the side's normal force by angle (its columns) and by
    height, their shares (the front within 45 and 90 deg, the half towards the bowl's wall,
    the lowest 10 mm of the side), the angle that carries the most, the highest patch touched,
    and the cap's share of the whole normal force. Patches go to the bins (of the angle bins
    and height bins) their centres lie in (a facet map: its triangles' centroids)."""
    side = patches.side_mask()
    force = m["normal_stress_Pa"] * m["areas_m2"]  # N per patch
    angle, height = patches.centres()
    a = np.clip((angle / 360.0 * patches.angles).astype(int), 0, patches.angles - 1)
    dh = (patches.top - patches.bottom) / patches.heights
    h = np.clip(((height - patches.bottom) / dh).astype(int), 0, patches.heights - 1)
    by_angle = np.bincount(a[side], force[side], patches.angles)
    by_height = np.bincount(h[side], force[side], patches.heights)
    total_side = float(by_angle.sum())
    ang = (patches.angle_centres() + 180.0) % 360.0 - 180.0  # -180 .. 180, front 0
    z = patches.height_centres()
    touched = np.unique(h[side & (m["contacts"] > 0)])

    def share(mask):
        return float(by_angle[mask].sum() / total_side) if total_side > 0 else None

    whole = float(force.sum())
    return {"angle_deg": ang.tolist(), "side_normal_force_by_angle_N": by_angle.tolist(),
            "height_m": z.tolist(), "side_normal_force_by_height_N": by_height.tolist(),
            "front_45_share": share(np.abs(ang) <= 45.0),
            "front_90_share": share(np.abs(ang) <= 90.0),
            "towards_wall_share": share(ang > 0), "towards_centre_share": share(ang < 0),
            "lowest_10mm_share": (float(by_height[z - patches.bottom <= 0.010].sum()
                                        / total_side) if total_side > 0 else None),
            "largest_angle_deg": float(ang[int(np.argmax(by_angle))]),
            "highest_touched_m": float(z[touched[-1]]) if len(touched) else None,
            "cap_share": float(force[~side].sum() / whole) if whole > 0 else None}


def report(scene, res: dict) -> tuple[dict, dict] | None:
    """(the summary's ``surface`` entry: patches, totals, probe, warnings; the map) of a run
    with a tally, None without one."""
    patches, tally = scene.tally, res.get("tally")
    if patches is None or tally is None:
        return None
    m = maps(patches, tally, res["replicas"])
    out = {"patches_def": describe(patches), "totals": totals(patches, m, tally, res["replicas"]),
           "profile": profile(patches, m)}
    if patches.probe:
        out["probe"] = probe(patches, m, *patches.probe)
    warn = []
    if not np.all(np.isfinite(m["normal_stress_Pa_sem"])):
        warn.append(f"the surface map's window holds fewer than {MIN_CHUNKS} chunks: its "
                    "patches have no standard errors; lengthen the window")
    elif not out["totals"]["patch_errors_levelled_off"]:
        warn.append("the surface map's block errors had not levelled off on every patch: the "
                    "window is short against the flow's correlation time")
    out["warnings"] = warn
    return out, m


def describe(patches) -> dict:
    """The patches in words and numbers (the JSON's ``surface.patches_def``)."""
    if patches.facets:
        return {"facets": patches.count, "assignment": "facets (the mesh's own triangles)",
                "side_facets": int(patches.side_mask().sum()),
                "impact_speed_m_s": patches.impact_speed,
                "angle": "deg from the rod's direction of motion, 90 towards the bowl's wall",
                "quantities": [f"{n} ({u})" for n, u in QUANTITIES],
                "histograms": list(HISTOGRAMS), "wall": patches.wall}
    return {"angle_bins": patches.angles, "height_bins": patches.heights,
            "height_step_m": (patches.top - patches.bottom) / patches.heights,
            "cap_rings": patches.rings, "assignment": "smooth" if patches.smooth else "nearest",
            "impact_speed_m_s": patches.impact_speed,
            "angle": "deg from the rod's direction of motion, 90 towards the bowl's wall",
            "quantities": [f"{n} ({u})" for n, u in QUANTITIES],
            "histograms": list(HISTOGRAMS), "wall": patches.wall,
            "cap_patch_area_m2": math.pi * patches.radius**2 / (patches.angles * patches.rings)}
