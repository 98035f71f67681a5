"""Batch sweeps: one function over many parameter sets, vmapped and sharded over devices.

``sweep(fn, batch)`` evaluates ``fn`` (a pure function of one parameter pytree) for every
entry of ``batch`` (the same pytree with a leading batch axis) as one jitted ``vmap`` whose
batch axis is sharded over the devices (``jax.sharding``: a one-axis mesh, each device holding
a contiguous slice). A batch that does not divide evenly is padded with copies of its last
entry, which are dropped from the result. On one host this is all there is: with
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` a CPU offers N devices (tested), a GPU
machine its GPUs. Across hosts the same call runs under ``jax.distributed`` (see
docs/sweeps.md): every process calls ``jax.distributed.initialize()`` first, then ``sweep``
with the same global batch; ``jax.devices()`` then spans all hosts and each process computes its
devices' slice (no scheduler of our own).

The results are the numbers one device gives (each batch entry is computed alone by the vmapped
function; the sharding only decides where).
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from diffdem import compilation


def _batch_size(batch) -> int:
    sizes = {int(np.shape(x)[0]) for x in jax.tree_util.tree_leaves(batch)}
    if len(sizes) != 1:
        raise ValueError(f"every leaf of the batch needs the same leading size, got {sizes}")
    return sizes.pop()


def sweep(fn, batch, devices=None, axis_name: str = "batch", options: dict | None = None):
    """``fn`` over the leading axis of ``batch`` on ``devices`` (default: all, on every host);
    numpy results, the whole batch in every process. The vmap's axis is named ``axis_name``: a
    ``fn`` that runs the engine passes it to ``diffdem.engine.rollout`` (``axis_name=``) so the
    batch rebuilds its neighbour lists together, one branch rather than a rebuild at every step
    (a scalar reduction over the batch per step, across devices too). ``options``: XLA compiler
    options (as ``diffdem.compilation.jit`` takes them); a ``fn`` that runs the engine should
    pass ``compilation.ENGINE_OPTIONS``, with which diffdem compiles its own engine programs
    (on CPU without YNNPACK's fusions, with which the bowl's step ran slower:
    benchmarks/results/bowl_speed_cpu.md). Default: XLA's own."""
    devices = list(jax.devices() if devices is None else devices)
    size = _batch_size(batch)
    pad = (-size) % len(devices)

    def padded(x):
        x = np.asarray(x)
        return np.concatenate([x, np.repeat(x[-1:], pad, axis=0)]) if pad else x

    mesh = Mesh(np.array(devices), ("batch",))
    shard = NamedSharding(mesh, PartitionSpec("batch"))

    def place(x):  # each process fills only its own devices' slices (multi-host safe)
        return jax.make_array_from_callback(x.shape, shard, lambda index: x[index])

    placed = jax.tree_util.tree_map(lambda x: place(padded(x)), batch)
    opts = None if options is None else (compilation.xla_options(options) or None)
    out = jax.jit(jax.vmap(fn, axis_name=axis_name), out_shardings=shard,
                  compiler_options=opts)(placed)

    def gather(x):
        if not x.is_fully_addressable:  # several hosts: every process gets the whole batch
            from jax.experimental import multihost_utils

            x = multihost_utils.process_allgather(x, tiled=True)
        return np.asarray(x)[:size]

    return jax.tree_util.tree_map(gather, out)
