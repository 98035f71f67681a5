"""Calibration of contact parameters from measurements (the drop test first).

``preprocess`` turns a raw record into windows and features, ``lm`` is the Levenberg-Marquardt
optax transformation, ``fit`` holds the differentiable losses and the two-stage fit,
``drop_fit`` ties them to configs and reports, ``synthetic`` makes independent (scipy) test
records, ``plots`` draws the fit report.
"""
