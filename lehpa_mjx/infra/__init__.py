"""What every layer above shares, none of it specific to the exoskeleton: the command-line
conventions (cli), the process set-up of a command (runtime), background work, the
compilation cache, config validation, progress bars, the run's timeline, its CSV and
TensorBoard logs, pytree helpers and the package's paths. Imports nothing above it.
"""
