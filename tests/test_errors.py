"""Messages print numbers as plain numbers, whatever NumPy or JAX type carried them."""

import jax.numpy as jnp
import numpy as np
import pytest

from diffdem.errors import InputError, plain
from diffdem.materials import check_positive, check_range
from diffdem.scales import check_time_step


@pytest.mark.parametrize("value, text", [
    (np.float64(0.1625), "0.1625"), (np.float32(0.5), "0.5"), (np.int64(3), "3"),
    (jnp.asarray(2.5), "2.5"), (np.array([1.0, np.nan]), "[1.0, nan]"), (float("inf"), "inf"),
    ([np.float64(1e-6), 2], "[1e-06, 2]"), (True, "True"), ("abc", "'abc'"),
])
def test_plain(value, text):
    assert plain(value) == text


@pytest.mark.parametrize("call", [
    lambda: check_positive(np.float64(-0.1625), "ball.radius"),
    lambda: check_range(np.float64(0.75), "ball.poisson_ratio", -1.0, 0.5, closed=False),
    lambda: check_time_step(np.float64(-1e-7), 2e-5),
])
def test_validators_print_plain_numbers(call):
    with pytest.raises(InputError) as info:
        call()
    message = str(info.value)
    assert "np." not in message and "float64" not in message
