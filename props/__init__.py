"""PROPS and its baselines: pure computation over Gaussian policies, replays and costs.

Nothing here knows of the bus. torch is imported only by the modules that need it (gradient
cross-checks), so a rollout worker that imports props.sampling stays light.
"""
