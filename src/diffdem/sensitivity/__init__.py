"""Sensitivities of a scene's outputs to its parameters, by derivatives through the scene.

``drop``: forward-mode derivatives (``jax.jacfwd``) of the drop test's peak forces, impact
times and contact durations with respect to the contact, material and test parameters, with
the normalised sensitivities ∂ln y/∂ln θ and a tornado chart.
"""

from diffdem.sensitivity.drop import DROP_PARAMETERS, drop_outputs, drop_sensitivities
from diffdem.sensitivity.plots import plot_tornado

__all__ = ["DROP_PARAMETERS", "drop_outputs", "drop_sensitivities", "plot_tornado"]
