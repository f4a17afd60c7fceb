"""`rgbx dataset check`: validate a dataset folder in any registered format and summarise it."""
from __future__ import annotations

import enum
from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from adapt.cli._common import emit
from scenarios.check import check_dataset
from scenarios.readers import FORMATS

FormatName = enum.Enum("FormatName", {n: n for n in ("auto", *FORMATS)}, type=str)

dataset_app = typer.Typer(help="Inspect and validate paired RGB-X datasets.",
                          no_args_is_help=True)


def _print_table(summary: dict, console: Console) -> None:
    head = (f"{summary['path']} ({summary['format']}): {summary['pairs']} pairs, "
            f"{summary['labelled']} labelled, {summary['boxes']} boxes")
    console.print(head)
    for key in ("classes", "scenes", "splits", "sizes"):
        if summary.get(key):
            table = Table(key, "count", title=None, show_edge=False)
            for name, count in summary[key].items():
                table.add_row(str(name), str(count))
            console.print(table)
    skipped = summary["skipped"]
    console.print(f"skipped: {skipped['count']}")
    for r in skipped["reasons"]:
        console.print(f"  {r['name']}: {r['reason']}", markup=False, highlight=False)
    if "scenes_csv_unmatched" in summary:
        u = summary["scenes_csv_unmatched"]
        console.print(f"scenes.csv rows that name no pair: {u['count']} ({', '.join(u['names'])})",
                      markup=False, highlight=False)


@dataset_app.command("check")
def check(
    path: Path = typer.Argument(..., help="dataset folder"),
    format: FormatName = typer.Option(FormatName.auto, "--format", help="dataset format"),
    skip_bad: bool = typer.Option(False, "--skip-bad",
                                  help="skip and count bad pairs instead of failing"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
    labels: str = typer.Option(None, "--labels",
                               help="label folder of a pair folder (e.g. labels_rgb)"),
    split: str = typer.Option(None, "--split", help="only this split (formats with splits)"),
) -> None:
    """Decode every pair, check images, boxes and classes, and summarise counts."""
    options = {k: v for k, v in (("labels", labels), ("split", split)) if v is not None}
    err = Console(stderr=True)
    with Progress(TextColumn("checking"), BarColumn(), MofNCompleteColumn(),
                  TimeRemainingColumn(), console=err, transient=True,
                  disable=not err.is_terminal) as bar:
        task = bar.add_task("check", total=None)

        def progress(done: int, total: int, info: str) -> None:
            bar.update(task, completed=done, total=total)

        summary = check_dataset(path, format=format.value, skip_bad=skip_bad,
                                progress=progress, **options)
    if as_json:
        emit(summary, True)
    else:
        _print_table(summary, Console())


def register(app: typer.Typer) -> None:
    """Add `rgbx dataset ...` to the `rgbx` app."""
    app.add_typer(dataset_app, name="dataset")
