"""The stack on ONNX Runtime: every frozen part exported as its own ONNX graph, and a detector
that runs them for every mode but ``late``.

Graphs (opset ``OPSET``, batch axis dynamic, image size fixed): ``rgb`` (normalised RGB -> its
BiFPN maps and the frame vector), ``rgb_head`` and ``x_head`` (each branch's own head), ``x``
(normalised X -> BiFPN maps) and ``x@SET`` for a set with its own X normalisation, ``set@SET`` (both branches
maps -> fused maps), ``head`` (fused maps -> class and box outputs) and ``head@SET`` for a set
with its own head normalisation, and ``classifier`` (frame
vector -> scene logits). Input normalisation, routing, box decoding and NMS stay in
torch, shared with the eager detector, so both decode the same raw outputs the same way.
``manifest.json`` holds the opset, the sha256 of every graph and of the model files it came
from. onnx and onnxruntime are an optional extra (``pip install 'rgbx[onnx]'``).
"""
from __future__ import annotations

import json
import tempfile
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from torch import nn

from detector.checkpoint import file_sha256
from detector.errors import ModelError
from detector.files import write_json
from detector.model import RGBXDetector

OPSET = 17
MODES = ("rgb", "x", "agnostic", "adaptive", "x-adapter")  # and fixed:NAME; not "late"
MANIFEST = "manifest.json"


def _need(module: str):
    try:
        return __import__(module)
    except ImportError:
        raise ModelError(f"the ONNX runtime needs {module}: pip install 'rgbx[onnx]'") from None


class _RGB(nn.Module):
    def __init__(self, m: RGBXDetector):
        super().__init__()
        self.m = m

    def forward(self, r):
        rb = self.m.backbone("rgb", r)
        return (*self.m.bifpn("rgb", rb), self.m.pool(rb, r))


class _X(nn.Module):
    def __init__(self, m: RGBXDetector):
        super().__init__()
        self.m = m

    def forward(self, t):
        return tuple(self.m.bifpn("x", self.m.backbone("x", t)))


class _Set(nn.Module):
    def __init__(self, fs: nn.Module, levels: int):
        super().__init__()
        self.fs, self.levels = fs, levels

    def forward(self, *maps):
        return tuple(self.fs(list(maps[: self.levels]), list(maps[self.levels:])))


class _Head(nn.Module):
    def __init__(self, class_net: nn.Module, box_net: nn.Module):
        super().__init__()
        self.class_net, self.box_net = class_net, box_net

    def forward(self, *maps):
        return (*self.class_net(list(maps)), *self.box_net(list(maps)))


class _Classifier(nn.Module):
    def __init__(self, classifier: nn.Module):
        super().__init__()
        self.classifier = classifier

    def forward(self, pooled):
        return self.classifier(pooled)  # logits: the novelty monitor reads them too


def _export(module: nn.Module, inputs: tuple[torch.Tensor, ...], path: Path, in_names: list[str],
            out_names: list[str]) -> None:
    onnx = _need("onnx")
    axes = {n: {0: "batch"} for n in in_names + out_names}
    with warnings.catch_warnings():  # the TorchScript exporter warns that it is legacy, and on traced branches
        warnings.simplefilter("ignore")
        torch.onnx.export(module.eval(), inputs, str(path), dynamo=False, opset_version=OPSET,
                          input_names=in_names, output_names=out_names, dynamic_axes=axes)
    onnx.checker.check_model(onnx.load(str(path)))


class _Examples:
    """Example inputs every graph is traced with (batch 2: the batch axis stays dynamic)."""

    def __init__(self, model: RGBXDetector):
        model.eval()
        s, self.levels = model.image_size, model.num_levels
        self.r, self.t = model.inputs(torch.rand(2, 3, s, s), torch.rand(2, 1, s, s))
        with torch.no_grad():
            rb = model.backbone("rgb", self.r)
            self.rgb_maps, self.pooled = model.bifpn("rgb", rb), model.pool(rb, self.r)
            self.x_maps = model.bifpn("x", model.backbone("x", self.t))

    def names(self, prefix: str) -> list[str]:
        return [f"{prefix}_{k}" for k in range(self.levels)]


def _set_graphs(model: RGBXDetector, name: str, ex: _Examples, out: Path, stem: str) -> dict[str, str]:
    """One bank set's graphs: its fusion and, if it has them, its own X normalisation and head."""
    graphs = {}
    fs = model.bank[name]
    if fs.has_xnorm:
        graphs["x"] = f"{stem.format('x')}.onnx"
        with model._x_norm_of(name):
            _export(_X(model), (ex.t,), out / graphs["x"], ["x"], ex.names("x"))
    if fs.has_headnorm:
        graphs["head"] = f"{stem.format('head')}.onnx"
        with model._head_norm_of(name):
            _export(_Head(model.head.class_net, model.head.box_net), tuple(ex.rgb_maps), out / graphs["head"],
                    ex.names("map"), ex.names("cls") + ex.names("box"))
    graphs["set"] = f"{stem.format('set')}.onnx"
    _export(_Set(fs, ex.levels), (*ex.rgb_maps, *ex.x_maps), out / graphs["set"], ex.names("rgb") + ex.names("x"),
            ex.names("fused"))
    return graphs


def export_entry(model: RGBXDetector, name: str, out: Path) -> dict[str, str]:
    """The graphs a bank entry adds: set ``name``'s (``set``, ``x`` and ``head`` when it has its
    own X and head normalisation) and the model's classifier (``classifier``), written into ``out``; returns
    {graph: file name}. A job calls it before it registers, so an agent on ONNX Runtime loads
    these (``OnnxDetector.load_entry``) instead of exporting the whole stack again."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ex = _Examples(model)
    graphs = _set_graphs(model, name, ex, out, "{}")
    graphs["classifier"] = "classifier.onnx"
    _export(_Classifier(model.classifier), (ex.pooled,), out / graphs["classifier"], ["pooled"], ["logits"])
    return graphs


def export(model: RGBXDetector, out: Path, models_dir: Path | None = None) -> dict:
    """Write every graph of ``model`` into ``out`` with its manifest; returns the manifest.
    ``models_dir``: where the model was loaded from (its files' sha256 go into the manifest)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ex = _Examples(model)
    graphs: dict[str, str] = {}

    def graph(key: str, module: nn.Module, inputs: tuple, in_names: list[str], out_names: list[str]) -> None:
        graphs[key] = f"{key}.onnx"
        _export(module, inputs, out / graphs[key], in_names, out_names)

    heads = ex.names("cls") + ex.names("box")
    graph("rgb", _RGB(model), (ex.r,), ["rgb"], ex.names("rgb") + ["pooled"])
    graph("rgb_head", _Head(model.rgb.class_net, model.rgb.box_net), tuple(ex.rgb_maps), ex.names("map"), heads)
    graph("x", _X(model), (ex.t,), ["x"], ex.names("x"))
    graph("x_head", _Head(model.x.class_net, model.x.box_net), tuple(ex.x_maps), ex.names("map"), heads)
    graph("classifier", _Classifier(model.classifier), (ex.pooled,), ["pooled"], ["logits"])
    for name in model.sets:
        for part, file in _set_graphs(model, name, ex, out, f"{{}}@{name}").items():
            graphs[f"{part}@{name}"] = file
    graph("head", _Head(model.head.class_net, model.head.box_net), tuple(ex.rgb_maps), ex.names("map"), heads)
    sources = {}
    if models_dir is not None:
        sources = {p.relative_to(models_dir).as_posix(): file_sha256(p) for p in sorted(Path(models_dir).rglob("*"))
                   if p.is_file() and p.suffix in (".safetensors", ".json")}
    m = {"kind": "rgbx_onnx", "opset": OPSET, "image_size": model.image_size, "levels": ex.levels,
         "sets": list(model.sets), "scenes": list(model.scenes), "graphs": graphs,
         "sha256": {k: file_sha256(out / v) for k, v in graphs.items()}, "sources": sources,
         "torch": torch.__version__, "onnx": _need("onnx").__version__}
    write_json(out / MANIFEST, m)
    return m


class OnnxDetector:
    """``predict`` of an RGBXDetector for the modes in MODES, with every network on ONNX
    Runtime. ``model`` is the eager stack the graphs came from: its input normalisation,
    routing and decoding are used as they are, so only the networks differ."""

    def __init__(self, model: RGBXDetector, onnx_dir: Path, threads: int | None = None):
        ort = _need("onnxruntime")
        onnx_dir = Path(onnx_dir)
        try:
            m = json.loads((onnx_dir / MANIFEST).read_text())
        except (OSError, ValueError) as e:
            raise ModelError(f"{onnx_dir}: not an rgbx ONNX export ({e})") from None
        if m.get("kind") != "rgbx_onnx" or m.get("image_size") != model.image_size or m.get("sets") != list(model.sets):
            raise ModelError(f"{onnx_dir}: exported from another stack (image size {m.get('image_size')}, sets "
                             f"{m.get('sets')}); export this one again with rgbx export")
        for k, v in m["graphs"].items():
            if file_sha256(onnx_dir / v) != m["sha256"][k]:
                raise ModelError(f"{onnx_dir / v}: its sha256 differs from the manifest's; export again")
        self._ort, self._options = ort, ort.SessionOptions()
        self._options.intra_op_num_threads = threads or torch.get_num_threads()
        self._options.inter_op_num_threads = 1
        self.model, self.manifest = model, m
        # a set that carries its own normalisation runs only on its own graphs: a missing one is a stale export
        for n in model.sets:
            for part, own in (("x", model.bank[n].has_xnorm), ("head", model.bank[n].has_headnorm)):
                if own != (f"{part}@{n}" in m["graphs"]):
                    why = "no" if own else "a stale"
                    raise ModelError(f"{onnx_dir}: {why} {part}@{n} graph for set {n!r}, which "
                                     f"{'carries' if own else 'does not carry'} its own normalisation; "
                                     f"export this stack again with rgbx export")
        self.sessions = {k: self._session(onnx_dir / v) for k, v in m["graphs"].items()}
        self.levels = m["levels"]

    def _session(self, path: Path):
        return self._ort.InferenceSession(str(path), self._options, providers=["CPUExecutionProvider"])

    def load_entry(self, name: str, files: dict[str, Path], sha256: dict[str, str]) -> None:
        """Run set ``name`` (and the classifier, when ``files`` has one) on a bank entry's own
        graphs (``export_entry``'s parts -> paths), each checked against its recorded sha256."""
        for part, path in files.items():
            if not Path(path).is_file() or file_sha256(path) != sha256[part]:
                raise ModelError(f"{path}: the {part} graph of bank set {name!r} is missing or differs "
                                 f"from its recorded sha256")
        fresh = {("classifier" if part == "classifier" else f"{part}@{name}"): self._session(path)
                 for part, path in files.items()}
        self.drop_set(name)  # a new version may lack the old one's own X or head normalisation
        self.sessions.update(fresh)

    def drop_set(self, name: str) -> None:
        for key in (f"set@{name}", f"x@{name}", f"head@{name}"):
            self.sessions.pop(key, None)

    def _run(self, graph: str, *arrays: np.ndarray) -> list[np.ndarray]:
        sess = self.sessions[graph]
        return sess.run(None, {i.name: a for i, a in zip(sess.get_inputs(), arrays)})

    @staticmethod
    def runs(mode: str) -> bool:
        return mode in MODES or mode.startswith("fixed:")

    def frame(self, r: np.ndarray) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
        """Normalised RGB (B, 3, S, S) -> (RGB BiFPN maps, frame vector, classifier logits)."""
        *rgb_maps, pooled = self._run("rgb", r)
        return rgb_maps, pooled, self._run("classifier", pooled)[0]

    def raw(self, rgb: torch.Tensor, x: torch.Tensor, mode: str = "adaptive", min_confidence: float = 0.5):
        """(class_out, box_out, probs, set names) of a batch: what decoding reads."""
        r, t = self.model.inputs(rgb, x)
        r, t = r.cpu().numpy(), t.cpu().numpy()
        rgb_maps, _pooled, logits = self.frame(r)
        probs = torch.softmax(torch.from_numpy(logits), dim=1)
        cls, box, names = self.outputs(mode, rgb_maps, t, probs, min_confidence)
        return cls, box, probs, names

    def outputs(self, mode: str, rgb_maps: list[np.ndarray], t: np.ndarray, probs: torch.Tensor,
                min_confidence: float = 0.5):
        """(class_out, box_out, set names) of ``mode`` from a batch's ``frame`` and normalised X
        ``t``: several modes share one RGB pass."""
        if not self.runs(mode):
            raise ModelError(f"the ONNX runtime runs modes {', '.join(MODES)} and fixed:NAME, not {mode!r}")
        L = self.levels
        if mode in ("rgb", "x"):
            out = self._run(f"{mode}_head", *(rgb_maps if mode == "rgb" else self._run("x", t)))
            return [torch.from_numpy(o) for o in out[:L]], [torch.from_numpy(o) for o in out[L:]], [None] * len(t)
        names = self.model.route(probs, mode, min_confidence)
        return (*self.fused_outputs(rgb_maps, t, names), names)

    def fused_outputs(self, rgb_maps: list[np.ndarray], t: np.ndarray, names: list[str]):
        """Fused head outputs (class_out, box_out as tensors) of frames routed to ``names``, one
        set per frame; each set runs on its own frames with its own X maps."""
        L = self.levels
        groups: dict[str, list[int]] = {}
        for i, n in enumerate(names):
            groups.setdefault(n, []).append(i)
        cls: list = [None] * L
        box: list = [None] * L
        for name, idx in groups.items():
            sel = slice(None) if len(groups) == 1 else np.asarray(idx)  # one set: no copies
            xg = self._run(f"x@{name}" if f"x@{name}" in self.sessions else "x", t[sel])
            fused = self._run(f"set@{name}", *[m[sel] for m in rgb_maps], *xg)
            out = self._run(f"head@{name}" if f"head@{name}" in self.sessions else "head", *fused)
            for k in range(L):
                for store, o in ((cls, out[k]), (box, out[L + k])):
                    if store[k] is None:
                        store[k] = np.empty((len(t), *o.shape[1:]), o.dtype)
                    store[k][sel] = o
        return [torch.from_numpy(c) for c in cls], [torch.from_numpy(b) for b in box]

    def predict(self, rgb: torch.Tensor, x: torch.Tensor, mode: str = "adaptive", min_confidence: float = 0.5,
                img_scale: torch.Tensor | None = None):
        """Detections per frame (boxes, scores, classes), decoded as the eager detector decodes."""
        cls, box, _probs, _names = self.raw(rgb, x, mode, min_confidence)
        return self.model.decode(cls, box, img_scale=img_scale)


@contextmanager
def exported(model: RGBXDetector, models_dir: Path | None = None, threads: int | None = None) -> Iterator[OnnxDetector]:
    """An OnnxDetector of ``model`` on graphs exported into a temporary folder, removed after."""
    with tempfile.TemporaryDirectory(prefix="rgbx-onnx-") as tmp:
        export(model, Path(tmp), models_dir)
        yield OnnxDetector(model, Path(tmp), threads=threads)
