"""Monocular pose estimation from the known ball size (seed eqs. 5-10)."""
