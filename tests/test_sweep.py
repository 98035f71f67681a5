"""Sweeps sharded over two (forced) CPU devices give the numbers of one device."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from diffdem.scenes.drop import DropParams, DropSetup, simulate_drop
    from diffdem.sweep import sweep

    setup = DropSetup(impacts=2, steps_per_contact=200)

    def peaks(e):
        return simulate_drop(DropParams(restitution=e), setup).peak_force

    e = jnp.linspace(0.3, 0.9, 7)  # 7 entries: uneven over 2 devices (padded)
    one = sweep(peaks, e, devices=jax.devices()[:1])
    all_ = sweep(peaks, e)
    print(json.dumps({"devices": len(jax.devices()), "one": one.tolist(),
                      "all": all_.tolist()}))
""")


def test_sweep_over_two_devices_gives_the_numbers_of_one():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
           "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                         text=True, timeout=300, check=True)
    import json

    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["devices"] == 2
    one, both = np.array(r["one"]), np.array(r["all"])
    assert one.shape == (7, 2)
    # each device runs the program compiled for its shard's size, which XLA may vectorise
    # differently: the same numbers to a few units in the last place (a padding or sharding
    # error would be of order one)
    np.testing.assert_allclose(one, both, rtol=1e-14, atol=0)
    assert np.all(np.diff(one[:, 1]) > 0)  # a livelier ball hits harder the second time


def test_sweep_refuses_a_ragged_batch():
    from diffdem.sweep import sweep

    with pytest.raises(ValueError, match="same leading size"):
        sweep(lambda t: t["a"] + t["b"], {"a": np.zeros(3), "b": np.zeros(4)})


def test_sweep_compiled_with_the_engines_options_gives_the_same_numbers():
    """``options`` (as ``compilation.jit`` takes them; one this XLA does not know is left out,
    as there) changes how the program is fused, not its numbers beyond rounding."""
    import jax.numpy as jnp

    from diffdem.compilation import ENGINE_OPTIONS
    from diffdem.sweep import sweep

    def f(x):
        return jnp.sin(x) * jnp.exp(-x) + jnp.sqrt(1.0 + x**2)

    x = jnp.linspace(0.0, 2.0, 9)
    np.testing.assert_allclose(sweep(f, x, options=ENGINE_OPTIONS), sweep(f, x), rtol=1e-14)
    np.testing.assert_allclose(sweep(f, x, options={"xla_cpu_no_such_option": True}),
                               sweep(f, x), rtol=1e-14)


MULTI = textwrap.dedent("""
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=sys.argv[2], num_processes=2,
                               process_id=int(sys.argv[1]))
    import jax.numpy as jnp
    from diffdem.scenes.drop import DropParams, DropSetup, simulate_drop
    from diffdem.sweep import sweep

    setup = DropSetup(impacts=2, steps_per_contact=200)
    out = sweep(lambda e: simulate_drop(DropParams(restitution=e), setup).peak_force,
                jnp.linspace(0.3, 0.9, 7))
    print(json.dumps({"devices": len(jax.devices()), "local": len(jax.local_devices()),
                      "out": out.tolist()}))
""")


def test_sweep_across_two_processes_under_jax_distributed_gives_the_numbers_of_one():
    """The multi-host path (two CPU processes standing in for two hosts, gloo collectives)."""
    import json
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    env.pop("XLA_FLAGS", None)
    procs = [subprocess.Popen([sys.executable, "-c", MULTI, str(i), f"127.0.0.1:{port}"],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    res = [json.loads(o[0].strip().splitlines()[-1]) for o in outs]
    assert all(r["devices"] == 2 and r["local"] == 1 for r in res)
    import jax

    from diffdem.scenes.drop import DropParams, DropSetup, simulate_drop

    setup = DropSetup(impacts=2, steps_per_contact=200)
    ref = np.stack([np.asarray(jax.jit(lambda e: simulate_drop(DropParams(restitution=e),
                                                               setup).peak_force)(e))
                    for e in np.linspace(0.3, 0.9, 7)])
    for r in res:
        np.testing.assert_allclose(np.array(r["out"]), ref, rtol=1e-12)
