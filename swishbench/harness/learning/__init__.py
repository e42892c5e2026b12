"""Measurements of the offline side: the learning curve (curve.py), poses an ensemble is
unsure of against Sobol poses (active.py)."""
