"""The service processes: samplers, planners, the coordinator (installed as abcrl.services)."""
