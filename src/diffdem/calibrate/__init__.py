"""Calibration of contact parameters from measurements.

Generic layer: ``lm`` (Levenberg-Marquardt as an optax transformation), ``least_squares``
(bounded named parameters, covariance, Birge scaling, the verdict, one generic fit),
``experiment`` (the interface an experiment implements, and joint fits). Experiments:
``drop`` (the sphere-drop test).
"""
