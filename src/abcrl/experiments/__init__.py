"""Experiments: offline Fig. 3 and Fig. 2, the paper's curves, reports and plots.

Imports the core and abcrl.files; a cluster comes in as a solver backend, never imported.
"""
