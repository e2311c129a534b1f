"""Rollout workers: the tasks (vehicle simulators, controllers, contexts, costs) and the
stateless worker process that runs them for a coordinator over Zenoh."""
