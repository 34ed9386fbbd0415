"""A corpus of bad inputs, made here: every COLMAP file of a small real model truncated at each
record boundary and inside each record, with bytes flipped, with trailing bytes, NaN in each
numeric field of a pose, a point and a camera, duplicate ids and names, an unknown camera model;
a wrong type for every config key, walked from the schema; missing, truncated, symlinked and
wrong-size photos and masks. Every case is one line naming the file or key and exit 2 (or, for
a flipped byte that leaves valid data, a model that loads), never a traceback, and nothing on
disk changes."""

import hashlib
import shutil
import struct
import typing

import numpy as np
import pytest
import yaml
from conftest import BRIGHTON
from pydantic import BaseModel
from typer.testing import CliRunner

from core.colmap_bin import (
    MODELS,
    BinPoints,
    read_cameras,
    read_images,
    read_points3D,
    write_cameras,
    write_images,
    write_points3D,
)
from core.config import Config
from core.scene import SceneError, load_scene
from orchestrator.cli import app

runner = CliRunner()
FILES = ("cameras.bin", "images.bin", "points3D.bin")
CASES = {"n": 0}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """Brighton Beach's model cut to its first 40 points, its photos where they are."""
    d = tmp_path_factory.mktemp("small") / "sparse"
    d.mkdir()
    src = BRIGHTON / "sparse" / "0"
    p = read_points3D(src / "points3D.bin")
    k, t = 40, int(p.track_offsets[40])
    sub = BinPoints(
        p.ids[:k], p.xyz[:k], p.rgb[:k], p.error[:k], p.track_offsets[: k + 1], p.track_image[:t], p.track_point2D[:t]
    )
    write_cameras(d / "cameras.bin", list(read_cameras(src / "cameras.bin").values()))
    write_images(d / "images.bin", read_images(src / "images.bin"))
    write_points3D(d / "points3D.bin", sub)
    load_scene(d, BRIGHTON / "images")  # the intact model loads
    return d


def boundaries(name: str, data: bytes) -> list[int]:
    """Byte offsets where each record of a COLMAP binary file starts (and where the last ends)."""
    (n,), off, out = struct.unpack_from("<Q", data, 0), 8, [8]
    for _ in range(n):
        if name == "cameras.bin":
            off += 24 + 8 * MODELS[struct.unpack_from("<i", data, off + 4)[0]][1]
        elif name == "images.bin":
            off = data.index(b"\0", off + 64) + 1
            off += 8 + 24 * struct.unpack_from("<Q", data, off)[0]
        else:
            off += 51 + 8 * struct.unpack_from("<Q", data, off + 43)[0]
        out.append(off)
    assert off == len(data)
    return out


def broken(small, tmp_path, name: str, data: bytes):
    """A copy of the small model with `name` replaced by `data`."""
    d = tmp_path / "m"
    shutil.rmtree(d, ignore_errors=True)
    shutil.copytree(small, d)
    (d / name).write_bytes(data)
    return d


def refused(model, *words) -> str:
    """load_scene fails with one SceneError line naming the model folder (and `words`)."""
    CASES["n"] += 1
    with pytest.raises(SceneError) as e:
        load_scene(model, BRIGHTON / "images")
    msg = str(e.value)
    assert "\n" not in msg and str(model) in msg and all(w in msg for w in words), msg
    return msg


def test_truncated_and_padded_colmap_files_are_one_line(small, tmp_path):
    for name in FILES:
        data = (small / name).read_bytes()
        cuts = boundaries(name, data)
        for b in [0, 4] + cuts[:-1] + [c + 5 for c in cuts[:-1]]:  # at each boundary and inside each record
            refused(broken(small, tmp_path, name, data[:b]), name)
        refused(broken(small, tmp_path, name, data + b"junk"), name, "bytes after the last")


def test_flipped_bytes_load_or_are_one_line(small, tmp_path):
    g = np.random.default_rng(0)
    for name in FILES:
        data = (small / name).read_bytes()
        for pos in g.choice(len(data), 40, replace=False):
            bad = bytearray(data)
            bad[pos] ^= 0xFF
            CASES["n"] += 1
            try:
                load_scene(broken(small, tmp_path, name, bytes(bad)), BRIGHTON / "images")
            except SceneError as e:  # anything else fails the test with its traceback
                assert "\n" not in str(e)


def test_nan_in_poses_points_and_cameras_and_duplicates_are_one_line(small, tmp_path):
    ims, cams, pts = read_images(small / "images.bin"), read_cameras(small / "cameras.bin"), None
    for field in range(7):  # qw qx qy qz tx ty tz of image 0
        bad = [im for im in read_images(small / "images.bin")]
        vec = bad[0].qvec if field < 4 else bad[0].tvec
        vec[field % 4 if field < 4 else field - 4] = np.nan
        d = broken(small, tmp_path, "images.bin", b"")
        write_images(d / "images.bin", bad)
        refused(d, bad[0].name, "non-finite pose")
    for axis in range(3):
        pts = read_points3D(small / "points3D.bin")
        pts.xyz[0, axis] = np.nan
        d = broken(small, tmp_path, "points3D.bin", b"")
        write_points3D(d / "points3D.bin", pts)
        refused(d, f"point {int(pts.ids[0])}", "non-finite")
    cam = next(iter(cams.values()))
    for k in range(len(cam.params)):
        c = read_cameras(small / "cameras.bin")[cam.camera_id]
        c.params[k] = np.nan
        d = broken(small, tmp_path, "cameras.bin", b"")
        write_cameras(d / "cameras.bin", [c])
        refused(d, f"camera {cam.camera_id}", "non-finite")
    dup = [im for im in read_images(small / "images.bin")]
    dup[1].name = dup[0].name  # two poses for one photo
    d = broken(small, tmp_path, "images.bin", b"")
    write_images(d / "images.bin", dup)
    refused(d, "images.bin", repr(dup[0].name), "more than once")
    dup = [im for im in read_images(small / "images.bin")]
    dup[1].image_id = dup[0].image_id  # one image's tracks credited to the other
    write_images(d / "images.bin", dup)
    refused(d, "images.bin", f"image id {dup[0].image_id}")
    write_images(d / "images.bin", ims)
    write_cameras(d / "cameras.bin", [cam, cam])
    refused(d, "cameras.bin", f"camera id {cam.camera_id}")
    data = bytearray((small / "cameras.bin").read_bytes())
    data[12:16] = struct.pack("<i", 99)
    refused(broken(small, tmp_path, "cameras.bin", bytes(data)), "cameras.bin", "unknown camera model id 99")


def bad_values(ann) -> list[str]:
    """YAML values of the wrong type (or out of range) for a field's annotation."""
    origin, args = typing.get_origin(ann), typing.get_args(ann)
    if origin is typing.Annotated:
        return bad_values(args[0])
    if origin is typing.Union:
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return bad_values(inner[0])
        return ["purple", "[2, 0, 0]", "[0.1]"]  # scene.background
    if origin is typing.Literal:
        return ["not_a_choice", "3"]
    if origin is tuple:
        return ["x", "[1]", "[1, 2, 3, 4, 5]"]
    if origin is list:
        return ["3", "[1, 2]"]
    return {
        int: ["true", "'12'", "3.5", "[1]"],
        float: [".nan", ".inf", "-.inf", "'x'", "true"],
        bool: ["'maybe'", "3"],
        str: ["[1]", "3"],
    }.get(ann, ["[1, 2]", "3"])  # paths


def leaves(model, prefix=""):
    for name, f in model.model_fields.items():
        t = f.annotation
        if isinstance(t, type) and issubclass(t, BaseModel):
            yield from leaves(t, prefix + name + ".")
        else:
            yield prefix + name, t


def test_a_wrong_type_for_every_config_key_is_one_line_naming_it(tmp_path):
    cfg = tmp_path / "s.yaml"
    cfg.write_text(
        yaml.safe_dump({"scene": {"colmap": str(BRIGHTON / "sparse/0"), "images": str(BRIGHTON / "images")}})
    )
    n = 0
    for key, ann in leaves(Config):
        for v in bad_values(ann):
            r = runner.invoke(app, ["validate", str(cfg), "--no-decode", "--set", f"{key}={v}"])
            lines = r.output.strip().splitlines()
            assert r.exit_code == 2 and len(lines) == 1 and f"--set {key}" in lines[0], (key, v, r.output)
            assert "Traceback" not in r.output
            n += 1
    CASES["n"] += n
    assert n > 200


def tree(root):
    return sorted(
        (str(p.relative_to(root)), hashlib.sha256(p.read_bytes()).hexdigest()) for p in root.rglob("*") if p.is_file()
    )


def test_bad_photos_and_masks_are_one_line_and_nothing_changes(tmp_path):
    import cv2

    def validate(images, masks=None, *words):
        CASES["n"] += 1
        c = {"scene": {"colmap": str(BRIGHTON / "sparse/0"), "images": str(images), "downscale": 2}}
        if masks is not None:
            c["scene"]["masks"] = str(masks)
        (tmp_path / "s.yaml").write_text(yaml.safe_dump(c))
        before = tree(tmp_path)
        r = runner.invoke(app, ["validate", str(tmp_path / "s.yaml")])
        assert tree(tmp_path) == before  # validate writes nothing and deletes nothing
        return r

    def bad(r, *words):
        lines = r.output.strip().splitlines()
        assert r.exit_code == 2 and len(lines) == 1 and all(w in lines[0] for w in words), r.output
        assert "Traceback" not in r.output

    imgs = tmp_path / "images"
    shutil.copytree(BRIGHTON / "images", imgs)
    first = sorted(imgs.iterdir())[0]
    good = first.read_bytes()
    first.write_bytes(good[: len(good) // 2])  # OpenCV would fill the rest with grey
    bad(validate(imgs), first.name, "truncated JPEG")
    first.unlink()
    bad(validate(imgs), first.name, "missing")
    h, w = cv2.imread(str(BRIGHTON / "images" / first.name)).shape[:2]
    cv2.imwrite(str(first), np.zeros((h // 2, w // 2, 3), np.uint8))
    bad(validate(imgs), first.name)
    first.write_bytes(good)
    links = tmp_path / "links"  # a NAS layout: the folder holds symlinks to the photos
    links.mkdir()
    for p in sorted(imgs.iterdir()):
        (links / p.name).symlink_to(p)
    assert validate(links).exit_code == 0
    (links / first.name).unlink()
    (links / first.name).symlink_to(tmp_path / "gone.JPG")  # a dangling link
    bad(validate(links), first.name, "missing")
    masks = tmp_path / "masks"
    masks.mkdir()
    cv2.imwrite(str(masks / f"{first.name}.png"), np.full((10, 10), 255, np.uint8))
    bad(validate(imgs, masks), first.name)


def test_bad_gcp_files_are_one_line_naming_the_file_and_line(tiny_scene, tmp_path):
    """gcp_list.txt broken every way a hand-edited one is: each `validate` is one line naming
    the file (and the line, where there is one), exit 2, and nothing on disk changes."""
    good = (tiny_scene / "gcp_list.txt").read_text().splitlines()
    crs, obs = good[0], good[1:]
    f = tmp_path / "gcp_list.txt"
    cfg = tmp_path / "s.yaml"
    scene = {"colmap": str(tiny_scene / "sparse/0"), "images": str(tiny_scene / "images"), "gcps": str(f)}
    cfg.write_text(yaml.safe_dump({"scene": scene}))
    fields = obs[0].split()
    cases = [
        ("", "empty"),
        (b"\x89PNG\r\n\x1a\n\x00\xff", "not a text file"),
        ("EPSG:999999\n" + "\n".join(obs), "CRS"),
        ("not a crs at all\n" + "\n".join(obs), "CRS"),
        (crs + "\n", "no GCP observations"),
        (crs + "\n" + " ".join(fields[:4]) + "\n" + "\n".join(obs), ":2:"),
        (crs + "\n" + " ".join(["x", *fields[1:]]) + "\n" + "\n".join(obs[1:]), ":2:"),
        (crs + "\n" + " ".join(["nan", *fields[1:]]) + "\n" + "\n".join(obs[1:]), "non-finite"),
        (crs + "\n" + " ".join([*fields[:5], "nope.png", fields[6]]) + "\n" + "\n".join(obs[1:]), "nope.png"),
        (crs + "\n" + " ".join([*fields[:3], "-5", fields[4], *fields[5:]]) + "\n" + "\n".join(obs[1:]), "outside"),
        (crs + "\n" + "\n".join(obs) + "\n" + " ".join([str(float(fields[0]) + 3), *fields[1:]]), "other coordinates"),
        (crs + "\n" + "\n".join(o for o in obs if o.split()[6] in ("gcp1", "gcp2")), "needs 3"),
    ]
    for text, needle in cases:
        CASES["n"] += 1
        f.write_bytes(text if isinstance(text, bytes) else text.encode())
        before = tree(tmp_path)
        r = runner.invoke(app, ["validate", str(cfg), "--no-decode"])
        lines = r.output.strip().splitlines()
        assert r.exit_code == 2 and len(lines) == 1 and str(f) in lines[0] and needle in lines[0], (needle, r.output)
        assert tree(tmp_path) == before
    CASES["n"] += 1
    f.unlink()
    r = runner.invoke(app, ["validate", str(cfg), "--no-decode"])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1 and "gcp_list.txt" in r.output, r.output


def test_zz_the_corpus_count(capsys):
    """How many bad inputs the corpus ran (docs/operations.md quotes it)."""
    with capsys.disabled():
        print(f"\nbad-input corpus: {CASES['n']} cases")
    assert CASES["n"] > 400
