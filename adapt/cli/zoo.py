"""CLI of the model zoo: `rgbx zoo list | show NAME | verify [NAME] | train NAME`."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from adapt.cli._common import emit, threads_option

zoo_app = typer.Typer(help="Trained base stacks shipped with rgbx: what they are, where they came from, "
                           "whether they still match the code.", no_args_is_help=True)


def _summary(m: dict) -> str:
    test = m["map50"]["test"]
    seconds = m["train"]["seconds"]
    took = f"{seconds / 60:.0f} min" if seconds else "?"
    return (f"{m['name']}: {m['protocol']}{' (' + m['hidden'] + ' hidden)' if m['hidden'] else ''}, "
            f"trained in {took} on {m['train']['machine']['cpu']}; test mAP@0.5 adaptive "
            f"{test['adaptive']['all']:.3f}, x {test['x']['all']:.3f}, rgb {test['rgb']['all']:.3f}")


@zoo_app.command("list")
def zoo_list(as_json: bool = typer.Option(False, "--json", help="print one JSON object")) -> None:
    """The shipped stacks, one line each."""
    from adapt.zoo import manifest, shipped

    ms = [manifest(n) for n in shipped()]
    emit({"stacks": [{k: m[k] for k in ("name", "plan", "hidden", "protocol", "command", "commit")} for m in ms]},
         as_json, "\n".join(_summary(m) for m in ms) or "no stacks shipped")


@zoo_app.command("show")
def zoo_show(name: str = typer.Argument(..., help="Stack name, e.g. demo-deploy-night."),
             as_json: bool = typer.Option(False, "--json", help="print the manifest as one JSON object")) -> None:
    """A stack's manifest: command, commit, world fingerprint, files, training time, mAP@0.5."""
    from adapt.zoo import manifest

    m = manifest(name)
    lines = [_summary(m), f"command: {m['command']}", f"commit: {m['commit']}",
             "world: " + json.dumps(m["world"], sort_keys=True), "recipe: " + json.dumps(m["recipe"], sort_keys=True),
             f"files: {len(m['files'])} ({m['dtype']})"]
    for split, modes in m["map50"].items():
        lines.append(f"mAP@0.5 on {split}:")
        lines += [f"  {mode:10s} " + "  ".join(f"{s} {v:.3f}" for s, v in per.items()) for mode, per in modes.items()]
    emit(m, as_json, "\n".join(lines))


@zoo_app.command("verify")
def zoo_verify(name: Optional[str] = typer.Argument(None, help="One stack (default: every shipped stack)."),
               as_json: bool = typer.Option(False, "--json", help="print one JSON object")) -> None:
    """Check the stacks' files, world, recipe and model config against today's code.

    Exit 2 when any stack is refused (stale or edited), after one line per stack.
    """
    from adapt.zoo import problems, shipped, train_command
    from detector.errors import ModelError

    names = [name] if name else shipped()
    res = {n: problems(n) for n in names}
    emit({"stacks": {n: {"ok": not p, "problems": p} for n, p in res.items()}}, as_json,
         "\n".join(f"{n}: ok" if not p else f"{n}: refused: {p[0]}" for n, p in res.items()) or "no stacks shipped")
    bad = [n for n, p in res.items() if p]
    if bad:
        raise ModelError(f"{len(bad)} stale or edited zoo stack(s): {', '.join(bad)}; retrain with "
                         f"`{train_command(bad[0])}`")


@zoo_app.command("train")
def zoo_train(name: str = typer.Argument(..., help="Stack name: PLAN-oracle or PLAN-deploy-SCENE."),
              work: Path = typer.Option(Path("zoo-work"), "--work", help="work folder (world, training caches; a "
                                        "rerun resumes)"),
              into: Optional[Path] = typer.Option(None, "--into", help="where the stack is written (default: the "
                                                  "installed zoo, adapt/stacks/)"),
              device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
              threads: Optional[int] = threads_option(),
              as_json: bool = typer.Option(False, "--json", help="print the manifest as one JSON object")) -> None:
    """Train a stack from nothing with its plan's recipe and store it in fp16 with its manifest.

    What `rgbx demo` and `rgbx loso` would train. Retrain only when the world or the model changed:
    every re-commit adds the stack's size to the history.
    """
    from adapt.cli._common import log_line, progress_bar, set_threads
    from adapt.zoo import manifest, parse_name, train

    parse_name(name)
    set_threads(threads)
    with progress_bar(name) as progress:
        dest = train(name, work, device=device, log=log_line, progress=progress, into=into)
    m = manifest(name) if into is None else json.loads((dest / "manifest.json").read_text())
    emit(m, as_json, f"wrote {dest}\n{_summary(m)}")


def register(app: typer.Typer) -> None:
    """Add `rgbx zoo ...` to the app."""
    app.add_typer(zoo_app, name="zoo")
