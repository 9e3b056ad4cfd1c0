"""Peer comparison with PySPH (issue 5): see compare.py."""
