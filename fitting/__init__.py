"""Optimisation: fitting the body (and later the face) to what the detectors saw."""
