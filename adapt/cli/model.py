"""CLI of the model part: `rgbx train base|detector|fusion|classifier`, `rgbx eval`, `rgbx bench`.

Datasets are opened here (``scenarios.readers.open_dataset``) and handed to the detector
library, which reads no file format itself. Progress goes to stderr, so ``--json`` stdout stays
one parseable object.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from adapt.cli._common import emit as _emit
from adapt.cli._common import open_data, progress_bar, set_threads, threads_option
from adapt.config import DEFAULT_SCORE, RUNTIMES
from detector.errors import ModelError

train_app = typer.Typer(help="Train the base stack or one part of it.", no_args_is_help=True)
err = Console(stderr=True)


# ------------------------------------------------------------------------------------ train
@train_app.command("base")
def train_base_cmd(
    data: Path = typer.Option(..., "--data", help="dataset folder (any registered format) with scenes"),
    out: Path = typer.Option(..., "--out", help="model directory to write (a rerun resumes it)"),
    preset: str = typer.Option("tiny", "--preset", help="tiny | demo | paper"),
    exclude_scene: Optional[str] = typer.Option(None, "--exclude-scene", help="leave this scene out entirely"),
    fusion: str = typer.Option("cbam", "--fusion", help="cbam | eca | shuffle"),
    head: str = typer.Option("x", "--head", help="x | rgb | trained: which head decodes fused maps"),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
    max_epochs: Optional[int] = typer.Option(None, "--max-epochs", help="cap detector and set epochs"),
    seed: int = typer.Option(0, "--seed"),
    threads: Optional[int] = threads_option(),
    score: str = typer.Option(DEFAULT_SCORE, "--score", help="novelty score of the monitor fitted afterwards "
                              "(msp | energy | mahalanobis | knn)"),
    as_json: bool = typer.Option(False, "--json", help="print the summary as one JSON object"),
) -> None:
    """Train both detectors, agnostic, x-adapter, one set per scene and the classifier; then fit
    and calibrate the novelty monitor on the known scenes (what `rgbx drive` needs)."""
    from adapt.novelty.base_fit import fit_base_monitor, monitor_splits
    from adapt.novelty.monitor import MonitorConfig
    from detector.checkpoint import load_models
    from detector.config import get_preset
    from detector.model import resolve_device
    from detector.train_base import train_base

    try:
        monitor_cfg = MonitorConfig(score=score)
    except ValueError as e:
        raise typer.BadParameter(str(e))

    set_threads(threads)
    get_preset(preset)
    ds = open_data(data)
    monitor_splits(ds, set(ds.scenes) - {exclude_scene})  # what the last step needs, checked first
    with progress_bar("train base") as progress:
        summary = train_base(ds, out, preset=preset, exclude_scene=exclude_scene, fusion=fusion, head=head,
                             device=device, max_epochs=max_epochs, seed=seed, progress=progress,
                             stage=lambda name, what: progress.set_label(f"{name} ({what})"))
        progress.set_label("novelty monitor")
        summary["monitor"] = fit_base_monitor(load_models(out, resolve_device(device)), out, ds, monitor_cfg)
    lines = [f"wrote {out} in {summary['seconds']} s"]
    for name, m in summary["stages"].items():
        best = m.get("best_map50", m.get("best_top1"))
        lines.append(f"  {name:<16} best {'top-1' if 'best_top1' in m else 'val mAP50'} {best:.3f} "
                     f"after {m['epochs']} epochs ({m['stopped']})")
    mon = summary["monitor"]
    lines.append(f"  monitor          {mon['score']} threshold {mon['threshold']:.4g} (TPR {mon['tpr_achieved']:.3f})")
    _emit(summary, as_json, "\n".join(lines))


@train_app.command("detector")
def train_detector_cmd(
    data: Path = typer.Option(..., "--data"),
    out: Path = typer.Option(..., "--out", help="folder for MODALITY.safetensors, metrics and the checkpoint"),
    modality: str = typer.Option(..., "--modality", help="rgb | x"),
    preset: str = typer.Option("tiny", "--preset"),
    device: str = typer.Option("auto", "--device"),
    max_epochs: Optional[int] = typer.Option(None, "--max-epochs"),
    seed: int = typer.Option(0, "--seed"),
    threads: Optional[int] = threads_option(),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Train one single-modal detector (early stopping on val mAP@0.5). Under torchrun it runs
    data-parallel (gloo on CPU, nccl on CUDA): torchrun --nproc_per_node 2 -m adapt train detector ..."""
    from dataclasses import replace

    from safetensors.torch import save_file

    from detector.config import get_preset, save_json
    from detector.data import prepare
    from detector.model import RGBXDetector
    from detector.train_base import split_indices
    from detector.train_detector import MODALITIES, train_detector

    set_threads(threads)
    if modality not in MODALITIES:
        raise ModelError(f"--modality {modality!r}: choose one of {', '.join(MODALITIES)}")
    p = get_preset(preset)
    cfg = replace(p.train, seed=seed, **({} if max_epochs is None else {"max_epochs": max_epochs}))
    ds = open_data(data)
    tr, va = split_indices(ds, set(ds.scenes) or None, seed)
    model = RGBXDetector.from_preset(p, list(ds.class_names), scenes=list(ds.scenes))
    with progress_bar(f"{modality} detector") as progress:
        metrics = train_detector(model, modality, prepare(ds, tr, model.image_size), prepare(ds, va, model.image_size),
                                 cfg, out_dir=out, device=device, progress=progress)
    import torch.distributed as dist

    if not dist.is_initialized() or dist.get_rank() == 0:
        branch = getattr(model, modality)
        save_file({k: v.detach().cpu().contiguous() for k, v in branch.state_dict().items()},
                  str(out / f"{modality}.safetensors"))
        save_json(getattr(model.config, modality), out / f"{modality}.branch.json", "branch")
        (out / f"{modality}.metrics.json").write_text(json.dumps(metrics, indent=2))
        _emit(metrics, as_json, f"{modality} detector: best val mAP50 {metrics['best_map50']:.3f} at epoch "
                                f"{metrics['best_epoch']} ({metrics['epochs']} epochs, {metrics['stopped']}, "
                                f"{metrics['world_size']} process(es)); wrote {out}")
    if dist.is_initialized():
        dist.destroy_process_group()


@train_app.command("fusion")
def train_fusion_cmd(
    models: Path = typer.Option(..., "--models", help="model directory (updated in place)"),
    data: Path = typer.Option(..., "--data"),
    name: str = typer.Option(..., "--name", help="set name (a scene name, agnostic, x-adapter, ...)"),
    scene: Optional[str] = typer.Option(None, "--scene", help="train on this scene only (default: all)"),
    init_from: Optional[str] = typer.Option(None, "--init-from", help="start from a copy of this set"),
    max_epochs: Optional[int] = typer.Option(None, "--max-epochs"),
    device: str = typer.Option("auto", "--device"),
    seed: int = typer.Option(0, "--seed"),
    threads: Optional[int] = threads_option(),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Train (or retrain) one fusion set on cached features and save it into the model directory."""
    from dataclasses import replace

    from detector.cache import FeatureCache
    from detector.checkpoint import load_models, save_models
    from detector.config import get_preset
    from detector.data import prepare
    from detector.train_base import split_indices
    from detector.train_fusion import train_fusion_set

    set_threads(threads)
    model = load_models(models, device=device)
    ds = open_data(data, model.class_names)
    if scene is not None and scene not in ds.scenes:
        raise ModelError(f"--scene {scene!r} is not a scene of {data} ({', '.join(ds.scenes)})")
    if init_from is not None and init_from not in model.sets:
        raise ModelError(f"--init-from {init_from!r}: no such set in {models} ({', '.join(model.sets)})")
    tr, va = split_indices(ds, {scene} if scene else set(ds.scenes), seed)
    p = get_preset(model.config.preset)
    cfg = replace(p.fusion_train, seed=seed, **({} if max_epochs is None else {"max_epochs": max_epochs}))
    with progress_bar(f"set {name}") as progress:
        caches = [FeatureCache.build(model, prepare(ds, idx, model.image_size), progress=progress) for idx in (tr, va)]
        if name in model.sets:
            model.remove_set(name)
        metrics = train_fusion_set(model, name, caches[0], caches[1], init_from=init_from, cfg=cfg, progress=progress)
    model.bank.meta[name] = {"scene": scene, "parent": init_from, "metrics": {"val_map50": metrics["best_map50"]}}
    save_models(model.cpu(), models)
    _emit(metrics, as_json, f"set {name}: best val mAP50 {metrics['best_map50']:.3f} after {metrics['epochs']} epochs; saved in {models}")


@train_app.command("classifier")
def train_classifier_cmd(
    models: Path = typer.Option(..., "--models"),
    data: Path = typer.Option(..., "--data"),
    device: str = typer.Option("auto", "--device"),
    seed: int = typer.Option(0, "--seed"),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Retrain the scene classifier on pooled features of the dataset's train/val items."""
    from detector.cache import FeatureCache
    from detector.checkpoint import load_models, save_models
    from detector.data import prepare
    from detector.train_base import split_indices
    from detector.train_classifier import train_classifier

    model = load_models(models, device=device)
    ds = open_data(data, model.class_names)
    unknown = [s for s in ds.scenes if s not in model.scenes]
    if unknown:
        raise ModelError(f"scenes {unknown} of {data} are not classifier scenes ({', '.join(model.scenes)})")
    tr, va = split_indices(ds, set(ds.scenes), seed)
    with progress_bar("classifier") as progress:
        caches = [FeatureCache.build(model, prepare(ds, idx, model.image_size), progress=progress) for idx in (tr, va)]
        metrics = train_classifier(model, caches[0].pooled(), caches[0].scenes, val_pooled=caches[1].pooled(),
                                   val_labels=caches[1].scenes, progress=progress)
    save_models(model.cpu(), models)
    _emit(metrics, as_json, f"classifier: val top-1 {metrics['val_top1']:.3f}; saved in {models}")


# ------------------------------------------------------------------------------------ eval
def eval_cmd(
    models: Path = typer.Option(..., "--models", help="model directory"),
    data: Path = typer.Option(..., "--data", help="dataset folder"),
    split: str = typer.Option("test", "--split", help="split to score (all = every item)"),
    modes: str = typer.Option("rgb,x,agnostic,adaptive,x-adapter", "--modes", help="comma-separated modes (fixed:NAME too)"),
    detections: Optional[Path] = typer.Option(None, "--detections", help="write this mode's detections (COCO results)"),
    mode: str = typer.Option("adaptive", "--mode", help="mode whose detections --detections writes"),
    min_confidence: float = typer.Option(0.5, "--min-confidence", min=0.0, max=1.0, help="adaptive: route to a scene set only above this"),
    n_boot: int = typer.Option(200, "--n-boot", help="bootstrap resamples for the 95 % intervals (0 = none)"),
    seed: int = typer.Option(0, "--seed"),
    device: str = typer.Option("auto", "--device"),
    threads: Optional[int] = threads_option(),
    runtime: str = typer.Option("torch", "--runtime", help="torch | onnx: the networks on ONNX Runtime (rgbx's onnx "
                                "extra; every mode but late); normalisation, routing and decoding stay torch's"),
    onnx_dir: Optional[Path] = typer.Option(None, "--onnx", help="with --runtime onnx: an `rgbx export` folder of "
                                            "these models (default: exported into a temporary folder first)"),
    as_json: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
) -> None:
    """COCO mAP per scene and mode (pycocotools), bootstrap intervals, classifier top-1."""
    import contextlib

    from detector.checkpoint import load_models
    from detector.evaluate import available_modes, evaluate, format_table, write_detections
    from detector.model import MODES

    if runtime not in RUNTIMES:
        raise ModelError(f"eval: --runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
    if onnx_dir is not None and runtime != "onnx":
        raise ModelError("eval: --onnx goes with --runtime onnx")
    n_threads = set_threads(threads)
    mode_list = [m.strip() for m in modes.split(",") if m.strip()]
    if detections is not None and mode not in mode_list:
        mode_list.append(mode)
    model = load_models(models, device=device)
    bad = [m for m in mode_list if m not in MODES and not m.startswith("fixed:")]
    if bad:
        raise ModelError(f"unknown mode {bad[0]!r}; known: {', '.join(MODES)}, fixed:NAME")
    if detections is not None and mode not in available_modes(model, [mode]):
        raise ModelError(f"--mode {mode!r}: the model in {models} has no set for it ({', '.join(model.sets)})")
    ds = open_data(data, model.class_names)
    with contextlib.ExitStack() as stack:
        onnx = None
        if runtime == "onnx":
            from detector.onnx_runtime import OnnxDetector, exported

            if model.device.type != "cpu":
                raise ModelError("eval: --runtime onnx runs on the CPU (give --device cpu)")
            onnx = (stack.enter_context(exported(model, models, n_threads)) if onnx_dir is None
                    else OnnxDetector(model, onnx_dir, threads=n_threads))
        with progress_bar("evaluate") as progress:
            res = evaluate(model, ds, mode_list, split=None if split == "all" else split, min_confidence=min_confidence,
                           n_boot=n_boot, seed=seed, progress=progress, keep_detections=detections is not None, onnx=onnx)
    res["runtime"] = runtime
    res.pop("draws")  # 200 values per mode and scene: for pairing in code, too bulky to print
    if detections is not None:
        write_detections(detections, res.pop("_image_ids"), res.pop("_detections")[mode])
        res["detections_file"] = str(detections)
        res["detections_mode"] = mode
    res["models"], res["data"], res["split"] = str(models), str(data), split
    text = format_table(res) + (f"\nwrote {mode} detections to {detections}" if detections else "")
    _emit(res, as_json, text)


# ------------------------------------------------------------------------------------ bench
def bench_cmd(
    models: Optional[Path] = typer.Option(None, "--models", help="trained models directory"),
    data: Path = typer.Option(..., "--data"),
    preset: Optional[str] = typer.Option(
        None, "--preset", help="instead of --models: a fresh untrained stack of this preset (timing "
        "needs no weights), e.g. to measure the cache speed-up at another size"),
    image_size: Optional[int] = typer.Option(None, "--image-size", help="with --preset: override its image size"),
    backbone: Optional[str] = typer.Option(
        None, "--backbone", help="with --preset: a timm backbone name, or 'native' for the effdet config's own"),
    split: str = typer.Option("test", "--split"),
    frames: int = typer.Option(32, "--frames", help="mixed-scene frames timed"),
    repeats: int = typer.Option(5, "--repeats"),
    train_items: int = typer.Option(64, "--train-items", help="items of the fusion-epoch timing"),
    device: str = typer.Option("auto", "--device"),
    threads: Optional[int] = threads_option(),
    runtime: str = typer.Option("torch", "--runtime", help="torch | onnx: onnx also times rgb, agnostic and "
                                "adaptive on ONNX Runtime beside eager, on the same frames (needs rgbx's onnx extra)"),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Speed in one run on the same frames: latency per mode, ratios vs the sequential bound.

    Also: fusion training per epoch from cache vs full forward, and peak memory; with
    --runtime onnx, eager vs ONNX Runtime per mode at batch 1 and 8.
    """
    import torch

    from detector.bench import bench, format_bench
    from detector.checkpoint import load_models
    from detector.data import prepare

    n_threads = set_threads(threads)
    if runtime not in RUNTIMES:
        raise ModelError(f"bench: --runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
    if (models is None) == (preset is None):
        raise ModelError("bench: give exactly one of --models or --preset")
    if models is None and image_size is not None and (image_size <= 0 or image_size % 128):
        raise ModelError(f"bench: --image-size must be a multiple of 128 (BiFPN levels 3-7), got {image_size}")
    if models is not None and (image_size is not None or backbone is not None):
        raise ModelError("bench: --image-size and --backbone go with --preset, not with --models")
    if models is not None:
        model = load_models(models, device=device)
        ds = open_data(data, model.class_names)
    else:
        model, ds = _untrained(preset, data, image_size, backbone, device)
    idx = ds.indices(split=None if split == "all" else split) or list(range(len(ds)))
    ps = prepare(ds, idx[: max(frames, train_items) * 4], model.image_size)
    if runtime == "onnx" and model.device.type != "cpu":  # before minutes of eager timing
        raise ModelError("bench: --runtime onnx times the CPU (give --device cpu)")
    with progress_bar("bench") as progress:
        res = bench(model, ps, frames=frames, repeats=repeats, train_items=train_items, progress=progress)
    res["torch"] = torch.__version__
    text = format_bench(res)
    if runtime == "onnx":
        from detector.bench import format_runtime, mixed_order, runtime_latency
        from detector.onnx_runtime import exported

        with exported(model, models, n_threads) as onnx:
            res["runtimes"] = runtime_latency(model, onnx, ps, mixed_order(ps, frames), repeats)
        text += "\n" + format_runtime(res)
    _emit(res, as_json, text)


def export_cmd(
    models: Path = typer.Option(..., "--models", help="trained models directory (or a shipped zoo stack's folder)"),
    out: Path = typer.Option(..., "--out", help="folder to write (a previous export there is replaced)"),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Export the stack's networks to ONNX for `rgbx bench --runtime onnx` and deployment.

    One graph per part (RGB branch with the frame vector, RGB head, X branch and each set's own
    X normalisation, each fusion set, fused head, scene classifier), each checked by
    onnx.checker, and manifest.json (opset, sha256 of every graph and of the model files).
    Decoding and NMS stay in torch. Needs onnx and onnxruntime (rgbx's onnx extra)."""
    from detector.checkpoint import load_models
    from detector.files import atomic_folder
    from detector.onnx_runtime import MANIFEST, export

    model = load_models(models, "cpu")
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / MANIFEST).is_file())):
        raise ModelError(f"--out {out}: exists and is not an rgbx ONNX export (choose an empty or new folder)")
    with atomic_folder(out) as tmp:
        m = export(model, tmp, models)
    _emit(m | {"out": str(out)}, as_json,
          f"wrote {len(m['graphs'])} ONNX graphs (opset {m['opset']}) and {MANIFEST} to {out}")


def _untrained(preset: str, data: Path, image_size: Optional[int], backbone: Optional[str], device: str):
    """A random-init stack with every set the data's scenes route to: latency and training
    speed do not depend on the weights."""
    from detector.config import get_preset
    from detector.model import RGBXDetector, resolve_device

    ds = open_data(data)
    p = get_preset(preset)
    if backbone is not None:
        p.branch.backbone = None if backbone == "native" else backbone
    model = RGBXDetector.from_preset(p, list(ds.class_names), scenes=ds.scenes, image_size=image_size)
    for name in ("agnostic", *ds.scenes):
        model.add_set(name)
    model.set_trainable("none")
    return model.to(resolve_device(device)).eval(), ds


def register(app: typer.Typer) -> None:
    """Add this part's commands to the `rgbx` app."""
    app.add_typer(train_app, name="train")
    app.command("eval")(eval_cmd)
    app.command("bench")(bench_cmd)
    app.command("export")(export_cmd)
