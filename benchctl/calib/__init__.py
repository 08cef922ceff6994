"""Calibration model and solvers (FFT, EKF, maximum likelihood) and the Cramer-Rao bound."""
