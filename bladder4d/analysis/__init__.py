"""Correlation over time, regional curves, plots, VTU series and the HTML report."""

from bladder4d.analysis.correlation import pearson_over_time, regional_curve, stable_and_deforming

__all__ = ["pearson_over_time", "regional_curve", "stable_and_deforming"]
