"""One adaptation job: its resumable steps (`run`: labels, features, training, classifier,
monitor, gate, an optional refit of the accepted module, commit), where its boxes come from (`labels`), and the gate's rule as a pure
function (`gate.decide`). Runs in the agent or a worker process; may import `novelty`, `memory`,
`detector`; nothing in `agent`, `study` or `cli`."""
