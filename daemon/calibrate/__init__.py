"""``ftbridge calibrate``: plan, drive (over EGM) and solve a calibration run."""
