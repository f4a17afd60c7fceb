"""`rgbx env`: the environment results are computed in (packages, CPU, threads)."""
from __future__ import annotations

import json

import typer


def env(as_json: bool = typer.Option(False, "--json", help="print one JSON object (every package listed)")) -> None:
    """Print the Python, package versions, CPU model, core count and thread settings of this
    machine: what every `--json` report embeds as `env`, so a figure can be traced to its host."""
    import torch  # noqa: F401 - loaded so its thread count and CPU kernel level are reported

    from adapt.envinfo import environment

    e = environment(full=True)
    t = e["torch"]
    lines = [f"python {e['python']} on {e['platform']}",
             f"cpu: {e['cpu']}, {e['cores']} cores; torch threads {t['threads']} (interop {t['interop_threads']}), "
             f"kernels {t['cpu_capability']}",
             "vars: " + (", ".join(f"{k}={v}" for k, v in e["vars"].items()) or "none set"),
             f"commit: {e['commit'] or 'not a git checkout'}",
             f"packages ({len(e['all_packages'])}, sha256 {e['packages_sha256']}):"]
    lines += [f"  {k}=={v}" for k, v in e["all_packages"].items()]
    if as_json:
        typer.echo(json.dumps(e))  # the environment itself: no `env` key inside it
    else:
        typer.echo("\n".join(lines))


def register(app: typer.Typer) -> None:
    """Add `rgbx env` to the app."""
    app.command("env")(env)
