"""Style BC and plain BC for continuous car-following: observation, networks, training, model file.

Train with ``from driverstyle.learn.train import train`` (the function is not re-exported here, so
that ``driverstyle.learn.train`` stays the module).
"""

from driverstyle.learn.model import ALGOS, FORMAT_TAG, FORMAT_VERSION, StyleBCModel, TrainConfig, load, save
from driverstyle.learn.observation import FEATURE_NAMES, features_from_arrays, features_from_table, n_features
from driverstyle.learn.train import accel_rmse_per_driver

__all__ = [
    "ALGOS",
    "FEATURE_NAMES",
    "FORMAT_TAG",
    "FORMAT_VERSION",
    "StyleBCModel",
    "TrainConfig",
    "accel_rmse_per_driver",
    "features_from_arrays",
    "features_from_table",
    "load",
    "n_features",
    "save",
]
