"""Calibration procedures: recorded data in -> a validated ``CalibrationResult`` out."""
