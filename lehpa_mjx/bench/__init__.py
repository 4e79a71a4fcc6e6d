"""Benchmarks (`python -m lehpa_mjx.bench`): physics substeps/s (physics), the cold compile of
the training chunk and the sweep (compile), where a substep's time goes (profile) and the
training iteration's throughput and scaling (train); timing holds what they share."""
