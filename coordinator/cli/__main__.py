"""`python -m coordinator.cli`: the props-coord console script."""
from . import main

main()
