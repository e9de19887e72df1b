"""Uncertainty calibration for any Gaussian estimate of (α, ω): metrics and recalibration maps.

Lands with the estimation issues; the package exists now so that its place in the layout is fixed.
"""
