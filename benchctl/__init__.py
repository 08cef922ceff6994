"""benchctl: turntable IMU calibration bench controller."""

__version__ = "0.1.0"
