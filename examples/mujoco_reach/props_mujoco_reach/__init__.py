"""props-mujoco-reach: an example PROPS task plugin, a two-link MuJoCo arm reaching past random spheres.

Installed, it registers the task "mujoco-reach" (entry point group props.tasks); see README.md.
"""
from .task import ReachParams, ReachTask

__version__ = "0.1.0"
__all__ = ["ReachParams", "ReachTask", "__version__"]
