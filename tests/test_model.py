"""RGBXDetector: features, routing, modes, trainable parts, frozen BN, classifier growth."""
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from detector.classifier import SceneClassifier
from detector.config import FusionConfig
from detector.data import NORMALISATION
from detector.errors import ModelError
from detector.frame_stats import IMAGE_STATS
from detector.model import Features, RGBXDetector, resolve_device, to_batch

torch.set_num_threads(1)
SIZE = 64
CLASSES = ["car", "person", "bike"]


def _model(**kw) -> RGBXDetector:
    torch.manual_seed(0)
    m = RGBXDetector.from_preset("tiny", CLASSES, ["day", "night"], image_size=SIZE, **kw)
    for name in ("agnostic", "day", "night", "x-adapter"):
        m.add_set(name)
    return m


@pytest.fixture(scope="module")
def model():
    return _model()


def _images(b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, SIZE, SIZE, generator=g), torch.rand(b, 1, SIZE, SIZE, generator=g)


def test_frozen_features_shapes_and_no_list_mutation(model):
    rgb, x = _images()
    f = model.frozen_features(rgb, x)
    assert len(f.rgb) == len(f.x) == model.num_levels == 5
    assert [tuple(t.shape) for t in f.rgb] == [(2, 32, 8, 8), (2, 32, 4, 4), (2, 32, 2, 2), (2, 32, 1, 1), (2, 32, 1, 1)]
    assert f.pooled.shape == (2, model.pooled_dim)
    feats = model.backbone("rgb", model.normalize_rgb(rgb))
    n = len(feats)
    model.bifpn("rgb", feats)
    assert len(feats) == n  # effdet's BiFpn appends to its input; we pass a copy
    g = model.frozen_features(rgb, x)
    assert all(torch.equal(a, b) for a, b in zip(f.rgb + f.x, g.rgb + g.x))
    sub = f.index([1])
    assert torch.equal(sub.rgb[0][0], f.rgb[0][1]) and len(Features.cat([sub, sub])) == 2


def test_pooled_vector_is_last_map_average_then_style_then_image_statistics(model):
    """Layout of the frame vector: [GAP(last map) | mean, std of each of the first style_maps
    maps | image statistics of the RGB input]; an older model.json (no style_maps, no
    image_stats) keeps the last map only."""
    rgb, x = _images()
    r = model.normalize_rgb(rgb)
    maps = model.backbone("rgb", r)
    p = model.pool(maps, r)
    k = model.config.style_maps
    assert k == 2 and model.config.image_stats
    chans = [m.shape[1] for m in maps]
    start, stop = model.style_columns
    assert start == chans[-1] and stop == start + 2 * sum(chans[:k])
    assert model.image_columns == (stop, stop + IMAGE_STATS) and p.shape[1] == model.pooled_dim == stop + IMAGE_STATS
    torch.testing.assert_close(p[:, :start], maps[-1].mean(dim=(2, 3)))
    torch.testing.assert_close(p[:, start:start + chans[0]], maps[0].mean(dim=(2, 3)))
    torch.testing.assert_close(p[:, start + chans[0]:start + 2 * chans[0]], maps[0].std(dim=(2, 3), correction=0))
    # image statistics of the [0, 1] image, as OpenCV computes them
    img = rgb[0].permute(1, 2, 0).numpy().astype(np.float32)
    lap = cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.CV_32F, borderType=cv2.BORDER_ISOLATED)[1:-1, 1:-1]
    want = np.r_[img.mean((0, 1)), img.std((0, 1)), np.log(lap.var() + 1e-6)]
    np.testing.assert_allclose(p[0, stop:].numpy(), want, rtol=1e-4, atol=1e-4)
    with pytest.raises(ModelError, match="pass the RGB input"):
        model.pool(maps)
    old = RGBXDetector(replace(model.config, style_maps=0, image_stats=False), scenes=["day"])
    assert old.pooled_dim == chans[-1] and old.style_columns is None and old.image_columns is None
    with pytest.raises(ModelError, match="style_maps"):
        RGBXDetector(replace(model.config, style_maps=len(chans) + 1))


def test_rgb_backbone_runs_once_per_batch(model):
    calls = []
    h = model.rgb.backbone.register_forward_hook(lambda *a: calls.append(1))
    try:
        model.predict(*_images(), mode="adaptive")
    finally:
        h.remove()
    assert len(calls) == 1


def test_normalised_inputs_match_raw_inputs(model):
    rgb8 = np.random.default_rng(0).integers(0, 256, (2, SIZE, SIZE, 3), dtype=np.uint8)
    x8 = np.random.default_rng(1).integers(0, 256, (2, SIZE, SIZE), dtype=np.uint8)
    rgb, x = to_batch(rgb8, x8)
    assert rgb.shape == (2, 3, SIZE, SIZE) and x.shape == (2, 1, SIZE, SIZE) and float(rgb.max()) <= 1.0
    a = model.frozen_features(rgb, x)
    (rm, rs), (xm, xs) = NORMALISATION["rgb"], NORMALISATION["x"]
    rn = (rgb - torch.tensor(rm).view(1, 3, 1, 1)) / torch.tensor(rs).view(1, 3, 1, 1)
    b = model.frozen_features(rn, (x - xm[0]) / xs[0], normalized=True)
    assert all(torch.allclose(u, v, atol=1e-5) for u, v in zip(a.rgb + a.x, b.rgb + b.x))
    with pytest.raises(ModelError, match="input must be"):
        model.frozen_features(torch.rand(2, 3, 32, 32), x)


def test_mixed_batch_routing_equals_per_frame(model):
    rgb, x = _images(4)
    f = model.frozen_features(rgb, x)
    names = ["night", "agnostic", "night", "day"]
    fused = model.fuse(f, names)
    for i, name in enumerate(names):
        alone = model.fuse(f.index([i]), [name])
        for level in range(5):
            assert torch.allclose(fused[level][i], alone[level][0], atol=1e-6)
    # and the sets really differ, so a wrong grouping would be caught
    assert not torch.allclose(model.fuse(f, ["day"] * 4)[0], model.fuse(f, ["night"] * 4)[0])
    with pytest.raises(ModelError, match="unknown fusion set"):
        model.fuse(f, ["fog"] * 4)
    half = model.fuse(f.to(dtype=torch.float16), names)  # a float16 cache feeds the float32 sets
    assert half[0].dtype == torch.float32 and torch.allclose(half[0], fused[0], atol=2e-2)


def test_route_modes(model):
    probs = torch.tensor([[0.9, 0.1], [0.55, 0.45], [0.2, 0.8]])
    assert model.route(probs, "adaptive", 0.5) == ["day", "day", "night"]
    assert model.route(probs, "adaptive", 0.6) == ["day", "agnostic", "night"]
    assert model.route(probs, "agnostic") == ["agnostic"] * 3
    assert model.route(probs, "fixed:night") == ["night"] * 3
    assert model.route(probs, "x-adapter") == ["x-adapter"] * 3
    with pytest.raises(ModelError, match="unknown fusion set 'fog'"):
        model.route(probs, "fixed:fog")
    with pytest.raises(ModelError, match="unknown routing mode"):
        model.route(probs, "best")
    m = _model()
    m.grow_classifier("fog")  # a scene the classifier knows but the bank has no set for
    assert m.route(torch.tensor([[0.0, 0.0, 1.0]]), "adaptive", 0.5) == ["agnostic"]


@pytest.mark.parametrize("mode", ["rgb", "x", "agnostic", "adaptive", "x-adapter", "fixed:night"])
def test_predict_modes_structure(model, mode):
    out = model.predict(*_images(), mode=mode, min_confidence=0.0)
    assert len(out) == 2
    for fo in out:
        n = len(fo.scores)
        assert 0 < n <= 100
        assert fo.boxes.shape == (n, 4) and fo.boxes.dtype == np.float32
        assert fo.classes.dtype == np.int64 and fo.classes.min() >= 0 and fo.classes.max() < len(CLASSES)
        assert (fo.boxes >= 0).all() and (fo.boxes <= SIZE).all()
        assert (fo.boxes[:, 2] >= fo.boxes[:, 0]).all()
        assert np.all(np.diff(fo.scores) <= 1e-6)  # sorted by score
        assert fo.scene_probs.shape == (2,) and abs(fo.scene_probs.sum() - 1) < 1e-5
        assert fo.scenes == ["day", "night"] and fo.pooled.shape == (model.pooled_dim,)
        expected = {"rgb": None, "x": None, "agnostic": "agnostic", "x-adapter": "x-adapter",
                    "fixed:night": "night", "adaptive": fo.scene}[mode]
        assert fo.set_name == expected
    with pytest.raises(ModelError, match="unknown mode"):
        model.predict(*_images(), mode="fusion")


def test_x_adapter_ignores_rgb_and_fusion_does_not(model):
    rgb, x = _images()
    rgb2 = torch.rand_like(rgb)
    a = model.predict(rgb, x, mode="x-adapter")
    b = model.predict(rgb2, x, mode="x-adapter")
    assert np.array_equal(a[0].boxes, b[0].boxes) and np.array_equal(a[0].scores, b[0].scores)
    c = model.predict(rgb, x, mode="agnostic")
    d = model.predict(rgb2, x, mode="agnostic")
    assert not np.array_equal(c[0].scores, d[0].scores)


def test_fusion_mode_only_fusion_params_get_grads_and_bn_stats_frozen():
    m = _model()
    m.set_trainable("fusion:night")
    m.train()
    bn_before = {k: v.clone() for k, v in m.state_dict().items() if "running_mean" in k}
    assert bn_before
    rgb, x = _images()
    f = m.frozen_features(rgb, x)
    cls, box = m.head_outputs(m.fuse(f, ["night", "night"]))
    loss = sum(c.square().mean() for c in cls) + sum(b.square().mean() for b in box)
    loss.backward()
    opt = torch.optim.SGD(m.trainable_parameters(), lr=0.1)
    opt.step()
    with_grad = {n for n, p in m.named_parameters() if p.grad is not None}
    assert with_grad and all(n.startswith("bank.sets.night.") for n in with_grad)
    assert with_grad == {n for n, _ in m.bank.sets["night"].named_parameters(prefix="bank.sets.night")}
    after = m.state_dict()
    assert all(torch.equal(v, after[k]) for k, v in bn_before.items())
    assert not m.rgb.training and not m.x.training and not m.head.training and m.bank.sets["night"].training
    m.predict(rgb, x, mode="fixed:night")  # predicts in eval mode, then restores the training set
    assert m.bank.sets["night"].training and not m.rgb.training
    # control: in "x" mode the X branch's BN statistics do move (the check above can fail)
    m.set_trainable("x")
    m.train()
    m.x(m.normalize_x(x))
    changed = [k for k, v in bn_before.items() if k.startswith("x.") and not torch.equal(v, m.state_dict()[k])]
    assert changed and all(torch.equal(v, m.state_dict()[k]) for k, v in bn_before.items() if k.startswith("rgb."))


def test_trained_head_trains_with_its_set():
    m = _model(fusion=FusionConfig(head="trained"))
    m.set_trainable("fusion:day")
    assert all(p.requires_grad for p in m.head.parameters())
    assert not any(p.requires_grad for p in m.x.parameters())
    m.set_trainable("classifier")
    assert [n for n, p in m.named_parameters() if p.requires_grad] == ["classifier.linear.weight", "classifier.linear.bias"]
    with pytest.raises(ModelError, match="unknown trainable part"):
        m.set_trainable("fusion:fog")


def test_head_source_copies_the_branch_head():
    for source in ("x", "rgb"):
        m = _model(fusion=FusionConfig(head=source))
        branch = getattr(m, source)
        ref = dict(branch.class_net.named_parameters())
        for n, p in m.head.class_net.named_parameters():
            assert torch.equal(p, ref[n]) and p.data_ptr() != ref[n].data_ptr()
    with torch.no_grad():
        m.rgb.box_net.predict.conv_pw.bias.add_(1.0)  # "retraining" the branch
    assert not torch.equal(m.head.box_net.predict.conv_pw.bias, m.rgb.box_net.predict.conv_pw.bias)
    m.sync_head()
    assert torch.equal(m.head.box_net.predict.conv_pw.bias, m.rgb.box_net.predict.conv_pw.bias)


def test_classifier_growth_keeps_old_logits():
    torch.manual_seed(0)
    c = SceneClassifier(16, ["day", "night"])
    pooled = torch.randn(5, 16)
    before = c(pooled).detach().clone()
    c.grow("fog")
    after = c(pooled).detach()
    assert c.scenes == ["day", "night", "fog"] and after.shape == (5, 3)
    assert torch.equal(after[:, :2], before)
    assert torch.allclose(c.probs(pooled).sum(1), torch.ones(5))
    with pytest.raises(ModelError, match="already has"):
        c.grow("day")
    empty = SceneClassifier(16, [])
    assert empty(pooled).shape == (5, 0)
    empty.grow("day")
    assert empty(pooled).shape == (5, 1)


def test_add_copy_remove_sets():
    m = _model()
    m.add_set("fog", init_from="night", meta={"scene": "fog"})
    assert m.bank.meta["fog"] == {"scene": "fog", "parent": "night"}
    for (n1, a), (n2, b) in zip(m.bank.sets["fog"].named_parameters(), m.bank.sets["night"].named_parameters()):
        assert torch.equal(a, b) and a.data_ptr() != b.data_ptr()
    assert not any(p.requires_grad for p in m.bank.sets["fog"].parameters())  # frozen until chosen
    with pytest.raises(ModelError, match="already in the bank"):
        m.add_set("fog")
    with pytest.raises(ModelError, match="invalid fusion set name"):
        m.add_set("../evil")
    m.remove_set("fog")
    assert "fog" not in m.sets and m.sets == ["agnostic", "day", "night", "x-adapter"]
    assert m.bank.sets["x-adapter"].zero_rgb and not m.bank.sets["day"].zero_rgb


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ModelError, match="CUDA is not available"):
            resolve_device("cuda")


def test_decode_matches_effdet_bench(model):
    """Our decode is effdet's own post-processing: same boxes as DetBenchPredict on the X branch."""
    from effdet import DetBenchPredict

    _, x = _images()
    xn = model.normalize_x(x)
    with torch.no_grad():
        cls, box = model.branch_outputs("x", model.bifpn("x", model.backbone("x", xn)))
        total = sum(c[0].numel() for c in cls)  # at 64 px fewer than effdet's 5000 candidates
        ours = model.decode(cls, box, max_detection_points=total)
        info = {"img_scale": torch.ones(2), "img_size": torch.full((2, 2), float(SIZE))}
        bench = DetBenchPredict(model.x).eval()
        bench.max_detection_points = total
        ref = bench(xn, info).numpy()
    for d, r in zip(ours, ref):
        r = r[r[:, 4] > 0]
        assert np.allclose(d.boxes, r[:, :4], atol=1e-4) and np.allclose(d.scores, r[:, 4])
        assert np.array_equal(d.classes, r[:, 5].astype(np.int64) - 1)


def test_channel_attention_profile(model):
    rgb, x = _images(3)
    f = model.frozen_features(rgb, x)
    att = model.channel_attention(f, "day")
    assert att.shape == (5, 3, 2 * model.channels) and (att > 0).all() and (att < 1).all()
    g = f.index([0])
    assert np.allclose(model.channel_attention(g, "day")[:, 0], att[:, 0], atol=1e-6)


def test_single_channel_x_branch():
    torch.manual_seed(0)
    m = RGBXDetector.from_preset("tiny", CLASSES, ["day"], image_size=SIZE, x_in_chans=1)
    m.add_set("agnostic")
    assert m.x.backbone.conv_stem.weight.shape[1] == 1 and m.rgb.backbone.conv_stem.weight.shape[1] == 3
    assert m.normalize_x(_images()[1]).shape == (2, 1, SIZE, SIZE)
    out = m.predict(*_images(), mode="agnostic")
    assert len(out) == 2 and out[0].set_name == "agnostic"


def test_a_passthrough_set_decodes_as_the_x_detector_alone():
    """With the fused head a copy of the X head (FusionConfig.head "x"), a fresh x-passthrough set
    gives the X detector's own outputs: the start of the exposure study's set-x variants."""
    import dataclasses

    from detector.model import Features

    torch.manual_seed(0)
    m = RGBXDetector.from_preset("tiny", CLASSES, ["day"], image_size=SIZE).eval()
    assert m.config.fusion.head == "x"
    m.put_set("x-start", m.bank.new_set(cfg=dataclasses.replace(m.bank.cfg, conv_init="x-passthrough")))
    rgb, x = torch.rand(2, 3, SIZE, SIZE), torch.rand(2, 1, SIZE, SIZE)
    with torch.no_grad():
        r, t = m.inputs(rgb, x)
        x_maps = m.bifpn("x", m.backbone("x", t))
        fused = m.fuse(Features(m.bifpn("rgb", m.backbone("rgb", r)), x_maps, None), ["x-start"] * 2)
        got, want = m.head_outputs(fused), m.branch_outputs("x", x_maps)
    assert max(float((a - b).abs().max()) for a, b in zip(got[0] + got[1], want[0] + want[1])) < 1e-4
