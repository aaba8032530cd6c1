"""Simulators defined outside the abcrl package, as a user's would be."""
