"""Thin HTTP routes; the work they ask for lives in service/frames.py and service/enrollment.py."""
