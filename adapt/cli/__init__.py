"""The `rgbx` command line: one module per command group (render, data, model, memory, agent,
loso, viz, env, zoo), each registering its commands on the app in `_root`; `_common` holds the
console, JSON output, progress and thread settings they share. Commands check their input, call
the other rooms of `adapt` (and `detector`, `memory`, `scenarios`), and print; no logic of the
product lives here. `rgbx = adapt.cli:main`."""
from adapt.cli._root import USER_ERRORS, app, main

__all__ = ["USER_ERRORS", "app", "main"]
