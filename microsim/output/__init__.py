"""Presentation: time-space diagrams, heatmaps and their specs, terminal tables."""
