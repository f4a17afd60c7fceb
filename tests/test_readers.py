"""Readers of real formats: the shared samples (MSRS, LLVIP) when present, synthetic fixtures in
each real format, and every kind of bad input once."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from scenarios.check import check_dataset
from scenarios.errors import DataError
from scenarios.readers import FORMATS, detect_format, open_dataset
from scenarios.sample import DEFAULT_CLASSES

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
H, W = 24, 32


def real(name: str) -> Path:
    path = REAL / name
    if not path.is_dir():
        pytest.skip(f"real sample folder {path} is absent")
    return path


def img(seed: int, channels: int = 3, dtype=np.uint8, hi: int = 256, h: int = H, w: int = W):
    rng = np.random.default_rng(seed)
    shape = (h, w, channels) if channels > 1 else (h, w)
    return rng.integers(0, hi, shape).astype(dtype)


def write(path: Path, array: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), array)
    return path


def snapshot(root: Path) -> dict:
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*")}


# ----------------------------------------------------------------------------- real samples


def test_msrs_fusion_labels_counts_and_scenes():
    s = check_dataset(real("msrs"))
    assert s["format"] == "yolo"
    assert (s["pairs"], s["labelled"], s["boxes"]) == (50, 50, 252)
    assert s["classes"] == {"person": 193, "bicycle": 10, "car": 49}
    assert s["scenes"] == {"day": 10, "night": 40}
    assert s["sizes"] == {"640x480": 50} and s["skipped"]["count"] == 0


@pytest.mark.parametrize("labels, counts", [
    ("labels_rgb", {"person": 77, "bicycle": 7, "car": 50}),
    ("labels_thermal", {"person": 254, "bicycle": 17, "car": 44}),
])
def test_msrs_alternative_label_sets(labels, counts):
    ds = open_dataset(real("msrs"), labels=labels)
    got = {n: 0 for n in ds.class_names}
    for i in range(len(ds)):  # labels only: the images are decoded in the fusion test
        for k in ds.entries[i].objects.names:
            got[k] += 1
    assert got == counts


def test_msrs_three_channel_ir_becomes_one_channel():
    root = real("msrs")
    ds = open_dataset(root)
    i = [inf.name for inf in ds.infos].index("00001D")  # stored as RGB with R=G=B
    raw = cv2.imread(str(root / "thermal" / "00001D.png"), cv2.IMREAD_UNCHANGED)
    assert raw.ndim == 3
    s = ds[i]
    assert s.x.shape == (480, 640) and np.array_equal(s.x, raw[:, :, 0])
    assert s.rgb.shape == (480, 640, 3)
    bgr = cv2.imread(str(root / "rgb" / "00001D.png"))
    assert np.array_equal(s.rgb, bgr[:, :, ::-1])


def test_msrs_into_default_classes_by_name():
    ds = open_dataset(real("msrs"), classes=DEFAULT_CLASSES)
    base = open_dataset(real("msrs"))
    assert ds.class_names == list(DEFAULT_CLASSES)
    s, b = ds[0], base[0]
    names = [ds.class_names[k] for k in s.labels]
    assert names == [base.class_names[k] for k in b.labels]
    assert "bicycle" in names and list(s.labels) != list(b.labels)  # indices really moved


def test_llvip_partial_voc_labels():
    s = check_dataset(real("llvip"))
    assert s["format"] == "voc"
    assert (s["pairs"], s["labelled"], s["unlabelled"], s["boxes"]) == (47, 9, 38, 45)
    assert s["classes"] == {"person": 45} and s["scenes"] == {"night": 47}


# ----------------------------------------------------------------------------- pair folder


def make_folder(root: Path, n: int = 4, x_dir: str = "thermal", voc: bool = False) -> Path:
    classes = ["person", "bicycle", "car"]
    (root / "labels").mkdir(parents=True)
    class_lines = [f"{i} {c}" for i, c in enumerate(classes)]
    (root / "labels" / "classes.txt").write_text("\n".join(class_lines))
    rows = ["name,scene"]
    for i in range(n):
        name = f"f{i:02d}"
        write(root / "rgb" / f"{name}.png", img(i))
        write(root / x_dir / f"{name}.png", img(100 + i, channels=3 if i % 2 else 1))
        rows.append(f"{name},{'day' if i % 2 else 'night'}")
        if i == n - 1:
            continue  # last pair unlabelled
        if voc:
            objs = "".join(f"<object><name>{classes[k % 3]}</name><bndbox><xmin>{2 + k}</xmin>"
                           f"<ymin>3</ymin><xmax>{W + 1}</xmax><ymax>20</ymax></bndbox></object>"
                           for k in range(i))
            (root / "labels" / f"{name}.xml").write_text(f"<annotation>{objs}</annotation>")
        else:
            lines = [f"{k % 3} 0.5 0.5 0.25 0.5" for k in range(i)]
            (root / "labels" / f"{name}.txt").write_text("\n".join(lines))
    (root / "scenes.csv").write_text("\n".join(rows) + "\n")
    return root


@pytest.mark.parametrize("x_dir", ["thermal", "x", "ir", "gated"])
def test_folder_yolo(tmp_path, x_dir):
    root = make_folder(tmp_path / "ds", x_dir=x_dir)
    assert detect_format(root) == "yolo"
    ds = open_dataset(root)
    samples = list(ds)
    assert [s.labelled for s in samples] == [True, True, True, False]
    assert [len(s.boxes) for s in samples] == [0, 1, 2, 0]
    s = samples[2]
    assert s.boxes.dtype == np.float32 and s.labels.dtype == np.int64
    np.testing.assert_allclose(s.boxes[0], [W * 0.375, H * 0.25, W * 0.625, H * 0.75])
    assert s.x.shape == (H, W) and s.x.dtype == np.uint8 and s.scene == "night"
    assert samples[1].scene == "day"


def test_folder_voc_collects_names_and_clips_within_tolerance(tmp_path):
    root = make_folder(tmp_path / "ds", voc=True)
    (root / "labels" / "classes.txt").unlink()
    assert detect_format(root) == "voc"
    ds = open_dataset(root)
    assert ds.class_names == ["person", "bicycle"]  # first-seen order, only those used
    s = ds[2]
    assert s.boxes[:, 2].max() == W  # xmax W+1 is inside the 1 px tolerance and clipped


# ----------------------------------------------------------------------------- FLIR aligned


def make_flir(root: Path) -> Path:
    cats = [{"id": 1, "name": "person"}, {"id": 3, "name": "car"}]
    for split, frames in (("train", [1, 2]), ("val", [3])):
        images, anns = [], []
        for f in frames:
            stem = f"FLIR_{f:05d}"
            write(root / "JPEGImages" / f"{stem}_PreviewData.jpeg", img(f, channels=3))
            write(root / "JPEGImages" / f"{stem}_RGB.jpg", img(10 + f))
            images.append({"id": f, "file_name": f"{stem}_PreviewData.jpeg", "width": W,
                           "height": H, "scene": "night" if f == 2 else "day"})
            anns.append({"id": f, "image_id": f, "category_id": 3 if f == 2 else 1,
                         "bbox": [1, 2, 10, 5]})
        (root / "annotations").mkdir(parents=True, exist_ok=True)
        (root / "annotations" / f"{split}.json").write_text(
            json.dumps({"images": images, "annotations": anns, "categories": cats}))
    return root


def test_flir_aligned_coco(tmp_path):
    root = make_flir(tmp_path / "flir")
    assert detect_format(root) == "flir"
    ds = open_dataset(root)
    assert ds.class_names == ["person", "car"]
    assert [i.name for i in ds.infos] == ["FLIR_00001", "FLIR_00002", "FLIR_00003"]
    assert [i.split for i in ds.infos] == ["train", "train", "val"]
    s = ds[1]
    assert s.scene == "night" and s.image_id == 2 and s.labels.tolist() == [1]
    np.testing.assert_allclose(s.boxes, [[1, 2, 11, 7]])
    assert s.rgb.shape == (H, W, 3) and s.x.shape == (H, W)
    assert len(open_dataset(root, split="val")) == 1


def test_flir_aligned_release_voc(tmp_path):
    root = make_flir(tmp_path / "flir")
    for f in (root / "annotations").iterdir():
        f.unlink()
    (root / "annotations").rmdir()
    (root / "Annotations").mkdir()
    for f, name in ((1, "car"), (2, "person"), (3, "bicycle")):
        (root / "Annotations" / f"FLIR_{f:05d}_PreviewData.xml").write_text(
            f"<annotation><object><name>{name}</name><bndbox><xmin>1</xmin><ymin>2</ymin>"
            f"<xmax>9</xmax><ymax>8</ymax></bndbox></object></annotation>")
    (root / "align_train.txt").write_text("FLIR_00001_PreviewData\nFLIR_00002_PreviewData\n")
    (root / "align_validation.txt").write_text("FLIR_00003_PreviewData\n")
    ds = open_dataset(root)
    assert ds.format_name == "flir" and ds.class_names == ["car", "person", "bicycle"]
    assert [i.split for i in ds.infos] == ["train", "train", "validation"]
    assert ds[2].labels.tolist() == [2] and ds.entries[2].rgb.name == "FLIR_00003_RGB.jpg"
    assert len(open_dataset(root, split="validation")) == 1


def test_flir_v2_pair_map(tmp_path):
    root = tmp_path / "v2"
    t_name, r_name = "video-a-frame-000001-x.jpg", "video-b-frame-000001-y.jpg"
    write(root / "video_thermal_test" / "data" / t_name, img(1, channels=1))
    write(root / "video_rgb_test" / "data" / r_name, img(2))
    (root / "rgb_to_thermal_vid_map.json").write_text(json.dumps({r_name: t_name}))
    (root / "video_thermal_test" / "coco.json").write_text(json.dumps({
        "images": [{"id": 7, "file_name": f"data/{t_name}"}],
        "annotations": [{"id": 1, "image_id": 7, "category_id": 1, "bbox": [0, 0, 4, 4]}],
        "categories": [{"id": 1, "name": "person"}]}))
    ds = open_dataset(root)
    assert ds.format_name == "flir" and ds.infos[0].split == "video_thermal_test"
    assert ds.entries[0].rgb.name == r_name and len(ds[0].boxes) == 1


# ----------------------------------------------------------------------------- M3FD


def make_m3fd(root: Path) -> Path:
    for i, (scene, split) in enumerate([("daytime", "train"), ("night", "train"),
                                        ("night", "test")]):
        name = f"{i:05d}"
        write(root / "Vis" / f"{name}.png", img(i))
        write(root / "Ir" / f"{name}.png", img(50 + i, channels=1))
        (root / "meta").mkdir(parents=True, exist_ok=True)
        with open(root / "meta" / f"{scene}_{split}.txt", "a") as f:
            f.write(f"{name}\n")
        objs = [("People", 1, 1, 5, 9), ("Car", 10, 4, 30, 20), ("Bus", 2, 2, 8, 8)][: i + 1]
        xml = "".join(f"<object><name>{n}</name><bndbox><xmin>{a}</xmin><ymin>{b}</ymin>"
                      f"<xmax>{c}</xmax><ymax>{d}</ymax></bndbox></object>"
                      for n, a, b, c, d in objs)
        (root / "Annotation").mkdir(exist_ok=True)
        (root / "Annotation" / f"{name}.xml").write_text(f"<annotation>{xml}</annotation>")
    return root


def test_m3fd_scenes_splits_and_class_map(tmp_path):
    root = make_m3fd(tmp_path / "m3fd")
    assert detect_format(root) == "m3fd"
    s = check_dataset(root)
    assert s["scenes"] == {"daytime": 1, "night": 2} and s["splits"] == {"train": 2, "test": 1}
    assert (s["classes"]["People"], s["classes"]["Car"], s["classes"]["Bus"]) == (3, 2, 1)
    assert len(open_dataset(root, split="test")) == 1
    with pytest.raises(DataError, match="'Bus'"):
        open_dataset(root, classes=DEFAULT_CLASSES, class_map={"People": "person", "Car": "car"})
    mapped = open_dataset(root, classes=DEFAULT_CLASSES, class_map={
        "People": "person", "Car": "car", "Bus": None, "Motorcycle": "bicycle",
        "Lamp": None, "Truck": None})
    last = mapped[2]
    assert [mapped.class_names[k] for k in last.labels] == ["person", "car"]  # Bus dropped
    # with skip_bad, a pair holding an unmapped class is skipped, the others are read
    partial = open_dataset(root, skip_bad=True, classes=DEFAULT_CLASSES,
                           class_map={"People": "person", "Car": "car"})
    assert len(list(partial)) == 2 and "'Bus'" in partial.skipped[0][1]


# ----------------------------------------------------------------------------- STF


def make_stf(root: Path) -> Path:
    name = "2018-02-06_14-25-51_00400"
    rgb12 = img(1, dtype=np.uint16, hi=4096)
    gated10 = img(2, channels=1, dtype=np.uint16, hi=1024)
    write(root / "cam_stereo_left" / f"{name}.tiff", rgb12)
    write(root / "gated_full_acc_rect" / f"{name}.tiff", gated10)
    (root / "gt_labels" / "cam_left_labels_TMP").mkdir(parents=True)
    rest = " ".join(["0"] * 19)
    (root / "gt_labels" / "cam_left_labels_TMP" / f"{name}.txt").write_text(
        f"Pedestrian 0 0 0 1.5 2 10.5 20 {rest}\n"
        f"PassengerCar_is_group 0 0 0 12 3 30 22 {rest}\n"
        f"DontCare 0 0 0 0 0 5 5 {rest}\n")
    (root / "splits").mkdir()
    (root / "splits" / "test_dense_fog.txt").write_text("2018-02-06_14-25-51,00400\n")
    (root / "splits" / "test_dense_fog_day.txt").write_text("2018-02-06_14-25-51,00400\n")
    np.save(root.parent / "stf_raw.npy", np.stack([rgb12[..., ::-1].transpose(2, 0, 1)[0],
                                                   gated10]))
    return root


def test_stf_high_bit_tiff_and_kitti(tmp_path):
    root = make_stf(tmp_path / "stf")
    assert detect_format(root) == "stf"
    ds = open_dataset(root)
    s = ds[0]
    red12, gated10 = np.load(tmp_path / "stf_raw.npy")
    assert np.array_equal(s.rgb[:, :, 0], (red12 >> 4).astype(np.uint8))
    assert np.array_equal(s.x, (gated10 >> 2).astype(np.uint8))
    assert [ds.class_names[k] for k in s.labels] == ["Pedestrian", "PassengerCar"]  # DontCare out
    np.testing.assert_allclose(s.boxes[0], [1.5, 2, 10.5, 20])
    assert s.scene == "dense_fog_day" and ds.infos[0].split == "test"
    assert s.drive == "2018-02-06_14-25-51" and s.frame_index == 400


def test_every_format_is_in_the_table():
    assert set(FORMATS) == {"coco", "flir", "m3fd", "stf", "yolo", "voc"}
    for fmt in FORMATS.values():
        if fmt.name != "coco" or Path(__file__).parents[1].joinpath("scenarios/paired.py").exists():
            assert fmt.reader is not None


# ----------------------------------------------------------------------------- bad input


def _corrupt(root):
    (root / "thermal" / "f01.png").write_bytes(b"\x89PNG not really")
    return "f01.png"


def _mismatch(root):
    write(root / "thermal" / "f01.png", img(5, channels=1, h=H + 2))
    return "f01.png"


def _missing(root):
    (root / "thermal" / "f01.png").unlink()
    return "f01.png"


def _outside(root):
    (root / "labels" / "f01.txt").write_text("0 1.2 0.5 0.3 0.3\n")
    return "f01.txt"


def _unknown_id(root):
    (root / "labels" / "f01.txt").write_text("7 0.5 0.5 0.3 0.3\n")
    return "f01.txt"


def _bad_txt(root):
    (root / "labels" / "f01.txt").write_text("0 0.5 zero 0.3\n")
    return "f01.txt"


BREAKERS = {"corrupt image": _corrupt, "size mismatch": _mismatch, "missing partner": _missing,
            "box outside": _outside, "unknown class id": _unknown_id, "malformed txt": _bad_txt}


@pytest.mark.parametrize("kind", list(BREAKERS))
def test_bad_pair_fails_with_one_line_or_is_skipped(tmp_path, kind):
    root = make_folder(tmp_path / "ds")
    culprit = BREAKERS[kind](root)
    before = snapshot(root)
    with pytest.raises(DataError) as e:
        check_dataset(root)
    msg = str(e.value)
    assert "\n" not in msg and culprit in msg, msg
    s = check_dataset(root, skip_bad=True)
    assert s["pairs"] == 3 and s["skipped"]["count"] == 1
    assert s["skipped"]["reasons"][0]["name"] == "f01"
    assert culprit in s["skipped"]["reasons"][0]["reason"]
    assert snapshot(root) == before  # check writes nothing into the dataset


def test_bad_voc_xml_and_unknown_class_name(tmp_path):
    root = make_folder(tmp_path / "ds", voc=True)  # classes.txt present: names are checked
    (root / "labels" / "f01.xml").write_text("<annotation><object><name>dragon</name>"
                                             "<bndbox><xmin>1</xmin><ymin>1</ymin><xmax>4</xmax>"
                                             "<ymax>4</ymax></bndbox></object></annotation>")
    with pytest.raises(DataError, match=r"unknown class 'dragon' in .*f01\.xml"):
        open_dataset(root)
    (root / "labels" / "f02.xml").write_text("<annotation><object>")
    with pytest.raises(DataError, match=r"malformed VOC xml: .*f02\.xml"):
        open_dataset(root, class_names=["person", "bicycle", "car", "dragon"])
    ds = open_dataset(root, skip_bad=True)
    assert len(ds) == 2 and sorted(n for n, _ in ds.skipped) == ["f01", "f02"]


def test_malformed_coco_json(tmp_path):
    root = make_flir(tmp_path / "flir")
    (root / "annotations" / "val.json").write_text('{"images": [')
    with pytest.raises(DataError, match=r"malformed json: .*val\.json"):
        open_dataset(root)
    (root / "annotations" / "val.json").write_text(json.dumps({
        "images": [{"id": 3, "file_name": "FLIR_00003_PreviewData.jpeg"}],
        "annotations": [{"id": 1, "image_id": 3, "category_id": 9, "bbox": [0, 0, 2, 2]}],
        "categories": [{"id": 1, "name": "person"}]}))
    with pytest.raises(DataError, match="unknown category id 9"):
        open_dataset(root)
    assert len(open_dataset(root, skip_bad=True)) == 2


def test_unknown_format_and_layout(tmp_path):
    with pytest.raises(DataError, match="unrecognised dataset layout"):
        open_dataset(tmp_path)
    with pytest.raises(DataError, match="unknown dataset format"):
        open_dataset(tmp_path, format="kitti")
    with pytest.raises(DataError, match="use --format voc"):
        open_dataset(make_folder(tmp_path / "v", voc=True), format="yolo")
    with pytest.raises(DataError, match="has no option 'labels'"):
        open_dataset(make_m3fd(tmp_path / "m"), labels="labels_rgb")


def test_paired_coco_row_reads_what_the_writer_wrote(tmp_path):
    from scenarios.paired import write_paired
    from scenarios.sample import Sample

    samples = [Sample(name=f"s{i}", rgb=img(i), x=img(9 + i, channels=1), scene=scene,
                      boxes=np.array([[1, 1, 9, 9]] * i, np.float32),
                      labels=np.array([i % 3] * i, np.int64))
               for i, scene in enumerate(["day", "fog", "fog"])]
    root = write_paired(tmp_path / "coco", samples, DEFAULT_CLASSES)
    assert detect_format(root) == "coco"
    s = check_dataset(root)
    assert (s["format"], s["pairs"], s["boxes"]) == ("coco", 3, 3)
    assert s["scenes"] == {"day": 1, "fog": 2}
    assert s["classes"] == {"person": 0, "car": 1, "bicycle": 2}
    mapped = open_dataset(root, classes=["bicycle", "car", "person"])
    assert mapped[2].labels.tolist() == [0, 0]


# ----------------------------------------------------------------------------- reads stay inside
@pytest.mark.parametrize("name", ["../../outside.png", "/etc/hostname"])
def test_paired_coco_refuses_a_file_name_outside_its_folder(tmp_path, name):
    from scenarios.paired import PairedDataset
    from scenarios.world import render_dataset

    root = render_dataset(tmp_path / "w", ["day"], 1, size=64, seed=0)
    coco = json.loads((root / "annotations.json").read_text())
    coco["images"][0]["file_name"] = name
    (root / "annotations.json").write_text(json.dumps(coco))
    with pytest.raises(DataError, match="must be a path relative|leads outside"):
        PairedDataset(root)


@pytest.mark.parametrize("name", ["../../outside_PreviewData.jpeg", "/tmp/x_PreviewData.jpeg"])
def test_flir_refuses_a_file_name_outside_its_folder(tmp_path, name):
    root = make_flir(tmp_path / "flir")
    ann = root / "annotations" / "train.json"
    coco = json.loads(ann.read_text())
    coco["images"][0]["file_name"] = name
    ann.write_text(json.dumps(coco))
    with pytest.raises(DataError, match="must be a path relative|leads outside"):
        open_dataset(root)[0]


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_non_finite_box_is_refused_in_paired_coco_and_flir(tmp_path, bad):
    from scenarios.paired import PairedDataset
    from scenarios.world import render_dataset

    root = render_dataset(tmp_path / "w", ["day"], 2, size=64, seed=0)
    coco = json.loads((root / "annotations.json").read_text())
    coco["annotations"][0]["bbox"][2] = bad
    (root / "annotations.json").write_text(json.dumps(coco))  # json writes NaN / Infinity
    with pytest.raises(DataError, match="non-finite bbox"):
        PairedDataset(root)
    flir = make_flir(tmp_path / "flir")
    ann = flir / "annotations" / "train.json"
    coco = json.loads(ann.read_text())
    coco["annotations"][0]["bbox"][0] = bad
    ann.write_text(json.dumps(coco))
    with pytest.raises(DataError, match="non-finite"):
        open_dataset(flir)[0]


def test_splits_must_be_finite():
    from adapt.cli.render import parse_splits

    for text in ("nan,0.5", "0.7,inf", "-inf"):
        with pytest.raises(DataError, match="--splits must be numbers"):
            parse_splits(text)
