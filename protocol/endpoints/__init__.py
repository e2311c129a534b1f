"""The bus behind endpoints: one object per role that declares its tokens, queryables and
subscribers and hands plain bytes to plain handlers, so nothing outside protocol/ touches a zenoh
object. `coordinator.py` is the coordinator's side, `worker.py` the worker's."""
