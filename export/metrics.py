"""The error metrics of predicted joint angles: one definition for the evaluation and predict.

A leaf: numpy only, nothing of the package.  Per joint, over the rows given (the caller
chooses them: the valid targets):

NMSE
    the mean squared error over the variance of the recorded angles (a variance under
    1e-12 counts as 1e-12, so a joint that never moves gives a large, finite number);
MAE
    the mean absolute error, in the angles' units (degrees).
"""

import numpy as np


def metrics(pred, y):
    """Per-joint NMSE and MAE (degrees) of predictions ``(n, n_joints)``.

    Parameters
    ----------
    pred, y : ndarray, shape (n, n_joints)
        Predicted and recorded angles.

    Returns
    -------
    dict
        ``{"nmse": ndarray, shape (n_joints,), "mae": ndarray, shape (n_joints,)}``.
    """
    mse = ((pred - y) ** 2).mean(axis=0)
    var = y.var(axis=0)
    nmse = mse / np.where(var < 1e-12, 1e-12, var)
    return {"nmse": nmse, "mae": np.abs(pred - y).mean(axis=0)}
