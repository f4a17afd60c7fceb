"""The driving agent's runtime: the stream loop (`runtime.Agent`), frame sources, the worker that
runs queued jobs, and the buffer's split into conditions; the bank's files and their sync into
the model (hot reload) are `adapt.bank_files`, shared with the jobs. Crash-safety rules hold here: every write goes through the
store's transactions, and a frame is logged before its detections are used. May import
`novelty`, `job`, `memory`, `detector`, `scenarios`; nothing in `study` or `cli`."""
