"""The drop test as a calibration experiment.

``preprocess`` turns a raw record into windows and features, ``fit`` holds the differentiable
losses and the two-stage, multi-start fit of one record (jit/vmap), ``plan`` ties it to configs
and reports, ``experiment`` exposes a fitted record to joint fits, ``synthetic`` makes
independent (scipy) test records, ``plots`` draws the fit report.
"""

from diffdem.calibrate.drop.experiment import drop_experiment
from diffdem.calibrate.drop.plan import plan, run_plans, summary

__all__ = ["drop_experiment", "plan", "run_plans", "summary"]
