"""The statuses :func:`estimators.moments.compiled.row_correction` writes for each frame
(shared by it and its numba module, :mod:`estimators.moments._numba_ekf`)."""

#: A frame's status: no net light (its moments are undefined)
NO_LIGHT = 0
#: a posterior or its ``y^T S^-1 y`` not finite
DIVERGED = 1
#: a finite posterior whose exposed path leaves the sensor
OFF_SENSOR = 2
#: a finite posterior whose exposed path stays on the sensor
ON_SENSOR = 3
#: the innovation covariance S is not finite (the numpy path raises)
NOT_FINITE = 4
#: a negative or NaN pixel: off the one-pass moments (the numpy path's general moments)
OFF_PATH = 5
