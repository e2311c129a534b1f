"""`python -m rollout_worker.process CONFIG_JSON`: one simulation process (worker.WorkerProcess).

Started by props-worker --procs and by props-coord start's local workers; not a command for users.
"""
import sys

from rollout_worker.worker import config_from_json, process_main

if __name__ == "__main__":
    process_main(*config_from_json(sys.argv[1]))
