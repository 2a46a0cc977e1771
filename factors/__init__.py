"""GTSAM factors and estimators for single-link ranging plus planar visual odometry."""
