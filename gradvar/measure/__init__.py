"""The measurement of HOPG against SHPG at frozen checkpoints.

The flow of one checkpoint (:func:`measure_checkpoint`): critics (fitted afresh, or the run's
own) -> a reference bank and g_ref -> a measurement bank with exact beliefs -> oracle values
-> every estimator's per-step weights (:mod:`gradvar.measure.estimators`) -> one pass of the
batched gradient engine (:mod:`gradvar.measure.gradients`) -> streaming statistics
(:mod:`gradvar.measure.stats`) -> the decomposition and the verdict
(:mod:`gradvar.measure.verdict`). :mod:`gradvar.measure.training_log` measures the same
estimators during training, as a hook of the training loop.
"""

from gradvar.choices import UNITS
from gradvar.measure.config import MeasureConfig, MeasureError, defaults_for
from gradvar.measure.run import check_out, checkpoint_paths, measure, measure_checkpoint

__all__ = [
    "UNITS",
    "MeasureConfig",
    "MeasureError",
    "check_out",
    "checkpoint_paths",
    "defaults_for",
    "measure",
    "measure_checkpoint",
]
