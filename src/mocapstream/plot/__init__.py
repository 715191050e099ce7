"""Plots of a capture (docs/PLOT.md), drawn with matplotlib, imported when a figure is made."""
