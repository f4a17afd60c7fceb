"""`rgbx render`: synthetic paired datasets, drives, and the contrast table of the world."""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Optional

import typer

from adapt.cli._common import emit
from scenarios.errors import DataError

SPLIT_NAMES = ("train", "val", "test")


def parse_list(text: str | None) -> list[str] | None:
    """'a,b, c' -> ['a', 'b', 'c'] (None stays None)."""
    if text is None:
        return None
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise DataError(f"empty list {text!r}")
    return items


def parse_splits(text: str | None) -> dict[str, float] | None:
    """'0.7,0.15,0.15' -> {'train': 0.7, 'val': 0.15, 'test': 0.15} (2 values: train, val)."""
    if text is None:
        return None
    parts = parse_list(text)
    try:
        vals = [float(p) for p in parts]
        if not all(math.isfinite(v) for v in vals):  # float() takes 'nan' and 'inf'
            raise ValueError
    except ValueError:
        raise DataError(f"--splits must be numbers like 0.7,0.15,0.15, got {text[:80]!r}") from None
    if not 1 <= len(vals) <= len(SPLIT_NAMES):
        raise DataError(f"--splits takes 1 to {len(SPLIT_NAMES)} fractions, got {text!r}")
    return dict(zip(SPLIT_NAMES, vals))


class _Bar:
    """A rich progress bar on stderr that fits the (done, total, info) progress callback."""

    def __init__(self, label: str, total: int):
        from rich.console import Console
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                   TimeRemainingColumn)

        self.progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                                 MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                                 TimeRemainingColumn(), console=Console(stderr=True),
                                 transient=False)
        self.task = self.progress.add_task(label, total=total, info="")

    def __enter__(self):
        self.progress.__enter__()
        return self

    def __exit__(self, *exc):
        self.progress.__exit__(*exc)

    def __call__(self, done: int, total: int, info: str) -> None:
        self.progress.update(self.task, completed=done, total=total or None, info=info)


def _summary(out: Path, seconds: float, as_json: bool) -> None:
    from scenarios.paired import ANNOTATIONS

    with open(out / ANNOTATIONS) as f:
        coco = json.load(f)
    n, boxes = len(coco["images"]), len(coco["annotations"])
    rate = n / max(seconds, 1e-9)
    res = {"out": str(out), "pairs": n, "boxes": boxes, "seconds": round(seconds, 3),
           "pairs_per_s": round(rate, 1), "contact_sheet": str(out / "contact_sheet.png")}
    if as_json:
        emit(res, True)
    else:
        print(f"wrote {n} pairs, {boxes} boxes to {out} in {seconds:.1f} s ({rate:.1f} pairs/s); "
              f"contact sheet {out / 'contact_sheet.png'}")


def render(
    scenes: Optional[str] = typer.Option(None, "--scenes", help="Comma-separated scene names (default: all)."),
    per_scene: int = typer.Option(50, "--per-scene", help="Images per scene (also for --stats)."),
    size: int = typer.Option(256, "--size", help="Image size in pixels (square)."),
    modality: str = typer.Option("thermal", "--modality", help="X modality: thermal or gated."),
    seed: int = typer.Option(0, "--seed", min=0, help="Dataset seed."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output folder (paired-COCO layout)."),
    splits: Optional[str] = typer.Option(None, "--splits", help="Train,val,test fractions, e.g. 0.7,0.15,0.15."),
    drive: Optional[Path] = typer.Option(None, "--drive", help="Render a drive spec (JSON/YAML) instead."),
    density: Optional[float] = typer.Option(None, "--density", help="Mean objects placed per frame."),
    classes: Optional[str] = typer.Option(None, "--classes", help="Comma-separated classes (default person,car,bicycle)."),
    stats: bool = typer.Option(False, "--stats", help="Print the RGB-vs-X contrast table per scene; writes nothing."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    force: bool = typer.Option(False, "--force", help="Replace a non-empty --out."),
    sheet: int = typer.Option(3, "--sheet-per-scene", min=1, help="Pairs per scene on the contact sheet."),
) -> None:
    """Render a synthetic RGB-X dataset or drive (with a contact sheet), or print contrast stats."""
    from scenarios.contact import SheetCollector, contact_sheet
    from scenarios.drive import DriveSpec, render_drive
    from scenarios.sample import DEFAULT_CLASSES
    from scenarios.scenes import scene_names
    from scenarios.paired import check_out_dir
    from scenarios.world import (check_classes, check_density, check_modality, check_scenes,
                                 check_size, dataset_plan, render_dataset)

    scene_list = parse_list(scenes)
    class_list = tuple(parse_list(classes) or DEFAULT_CLASSES)
    if stats:
        from scenarios.stats import contrast_table, format_table

        check_size(size), check_modality(modality), check_classes(class_list)
        check_density(density)
        names = check_scenes(scene_list or scene_names())
        if per_scene < 1:
            raise DataError(f"--per-scene must be >= 1, got {per_scene}")
        table = contrast_table(names, per_scene, size, modality, seed, density, class_list)
        if as_json:
            emit({"modality": modality, "size": size, "per_scene": per_scene, "seed": seed, "scenes": table}, True)
        else:
            print(format_table(table, modality))
        return
    if out is None:
        raise DataError("--out is required (or use --stats)")
    t0 = time.perf_counter()
    if drive is not None:
        if scene_list is not None or splits is not None:
            raise DataError("--drive takes its scenes from the spec; drop --scenes/--splits")
        spec = DriveSpec.load(drive)
        check_out_dir(out, force)  # validate everything before the bar appears
        per_seg = min(s.frames for s in spec.segments)
        col = SheetCollector(sheet, stride=max(1, per_seg // max(sheet, 1)))
        with _Bar(f"drive {spec.name}", spec.frames) as bar:
            root = render_drive(spec, out, progress=bar, force=force, keep=col)
        class_names = spec.classes
    else:
        names = check_scenes(scene_list or scene_names())
        split_map = parse_splits(splits)
        check_size(size), check_modality(modality), check_classes(class_list)
        check_density(density)
        dataset_plan(names, per_scene, seed, split_map)
        check_out_dir(out, force)
        col = SheetCollector(sheet)
        with _Bar("render", len(names) * max(per_scene, 0)) as bar:
            root = render_dataset(out, names, per_scene, size, modality, seed, split_map,
                                  progress=bar, density=density, classes=class_list,
                                  force=force, keep=col)
        class_names = class_list
    seconds = time.perf_counter() - t0
    contact_sheet(col.samples, root / "contact_sheet.png", class_names, sheet)
    _summary(root, seconds, as_json)
    sys.stdout.flush()


def register(app: typer.Typer) -> None:
    """Add `render` to the `rgbx` app."""
    app.command("render")(render)
