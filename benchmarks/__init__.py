"""nightloc benchmarks: scripts run as ``python benchmarks/<name>.py`` (see benchmarks/RESULTS.md)."""
