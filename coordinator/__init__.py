"""The coordinator of a PROPS run: leases, replay, updates, progress, checkpoints, and the CLI."""
