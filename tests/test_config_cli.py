"""Config schema, `validate` and `inspect` on good and broken inputs."""

import json
import shutil

import pytest
import yaml
from conftest import BRIGHTON, ROOT
from typer.testing import CliRunner

from orchestrator.cli import app

runner = CliRunner()


def cfg_for(tmp_path, colmap, images, **scene):
    p = tmp_path / "scene.yaml"
    p.write_text(yaml.safe_dump({"scene": {"colmap": str(colmap), "images": str(images), **scene}, "output": "out"}))
    return p


def test_help_lists_commands():
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0
    for c in (
        "run",
        "plan",
        "train-block",
        "validate",
        "inspect",
        "status",
        "eval",
        "view",
        "submit",
        "demo",
        "demo-scene",
    ):
        assert c in r.output


def test_no_args_shows_help():
    r = runner.invoke(app, [])
    assert "Usage" in r.output


def test_validate_and_inspect_demo(demo_scene_dir, tmp_path):
    p = cfg_for(tmp_path, demo_scene_dir / "sparse" / "0", demo_scene_dir / "images")
    r = runner.invoke(app, ["validate", str(p)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["inspect", str(p), "--json"])
    info = json.loads(r.stdout)
    n_img = len(list((demo_scene_dir / "images").glob("*.png")))
    assert info["images"] == info["registered_images"] == n_img
    assert info["camera_models"] == ["PINHOLE"] and info["points"] > 1000
    assert info["exposure"].startswith("none recorded")  # the demo's PNGs carry no EXIF
    assert all(lo < hi for lo, hi in zip(info["bbox"]["min"], info["bbox"]["max"]))


def test_inspect_brighton():
    r = runner.invoke(app, ["inspect", str(ROOT / "configs" / "brighton_beach.yaml"), "--json"])
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)
    assert info["registered_images"] == 18 and info["points"] == 3390 and info["camera_models"] == ["SIMPLE_RADIAL"]
    assert info["exposure"] == "EXIF, 0.80-1.56x the median"
    r = runner.invoke(app, ["validate", str(ROOT / "configs" / "brighton_beach.yaml")])
    assert r.exit_code == 0, r.output
    assert "photo exposure: EXIF, 0.80-1.56x the median" in r.output
    line = next(x for x in r.output.splitlines() if "camera response from" in x)
    shadows, mid, highlights = (float(v) for v in line.split("power ")[1].split(" / "))
    assert highlights < mid < shadows  # the tone curve's shoulder


def test_paths_relative_to_yaml(demo_scene_dir, tmp_path):
    sub = tmp_path / "cfgs"
    sub.mkdir()
    shutil.copytree(demo_scene_dir, tmp_path / "scene")
    p = sub / "s.yaml"
    p.write_text(yaml.safe_dump({"scene": {"colmap": "../scene/sparse/0", "images": "../scene/images"}}))
    from core.config import load_config

    c = load_config(p)
    assert c.scene.colmap == (tmp_path / "scene" / "sparse" / "0").resolve()


def test_unknown_key_and_negative_downscale(demo_scene_dir, tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text(
        yaml.safe_dump(
            {"scene": {"colmap": "x", "images": "y", "downscale": -2, "tset_every": 3}, "trian": {"iterations": 5}}
        )
    )
    r = runner.invoke(app, ["validate", str(p)])
    assert r.exit_code == 2
    err = r.stderr
    assert str(p) in err
    assert "scene.downscale" in err and "-2" in err
    assert "scene.tset_every" in err and "trian" in err


def test_a_run_folder_written_before_a_key_was_retired_still_loads(tmp_path):
    """RUN_DIR/config.yaml lists every key of the version that wrote it: a retired key there
    is dropped with a warning naming the file and the key; any other unknown key still fails."""
    from core.config import ConfigError, load_config, save_config

    cfg = load_config(ROOT / "configs" / "brighton_beach.yaml")
    old = tmp_path / "run" / "config.yaml"
    save_config(cfg, old)
    data = yaml.safe_load(old.read_text())
    data["train"]["lambda_dssim"] = 0.2  # as versions before its removal wrote it
    old.write_text(yaml.safe_dump(data))
    with pytest.warns(UserWarning, match=r"config\.yaml: train\.lambda_dssim is no longer a setting"):
        again = load_config(old)
    assert again.model_dump() == cfg.model_dump()
    data["train"]["lambda_dsim"] = data["train"].pop("lambda_dssim")  # a misspelling is no retired key
    old.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="train.lambda_dsim"):
        load_config(old)


def test_missing_image(demo_scene_dir, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(demo_scene_dir, scene)
    victim = sorted((scene / "images").glob("*.png"))[3]
    victim.unlink()
    p = cfg_for(tmp_path, scene / "sparse" / "0", scene / "images")
    r = runner.invoke(app, ["validate", str(p)])
    assert r.exit_code == 2 and victim.name in r.stderr


def test_unreadable_image(demo_scene_dir, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(demo_scene_dir, scene)
    victim = sorted((scene / "images").glob("*.png"))[1]
    victim.write_bytes(b"not a png")
    p = cfg_for(tmp_path, scene / "sparse" / "0", scene / "images")
    r = runner.invoke(app, ["validate", str(p)])
    assert r.exit_code == 2 and victim.name in r.stderr and "unreadable" in r.stderr


def test_corrupt_binary(demo_scene_dir, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(demo_scene_dir, scene)
    f = scene / "sparse" / "0" / "images.bin"
    f.write_bytes(f.read_bytes()[:100])
    p = cfg_for(tmp_path, scene / "sparse" / "0", scene / "images")
    r = runner.invoke(app, ["validate", str(p)])
    assert r.exit_code == 2 and "sparse/0" in r.stderr and "cannot read" in r.stderr


def test_empty_model(tmp_path):
    import pycolmap

    d = tmp_path / "empty"
    d.mkdir()
    pycolmap.Reconstruction().write(str(d))
    (tmp_path / "imgs").mkdir()
    p = cfg_for(tmp_path, d, tmp_path / "imgs")
    r = runner.invoke(app, ["validate", str(p)])
    assert r.exit_code == 2 and str(d) in r.stderr and "no registered images" in r.stderr


def test_missing_model_folder(tmp_path):
    p = cfg_for(tmp_path, tmp_path / "nope", tmp_path)
    r = runner.invoke(app, ["validate", str(p)])
    assert r.exit_code == 2 and "nope" in r.stderr


def test_reject_distortion_when_asked():
    from core.scene import SceneError, load_scene

    with pytest.raises(SceneError, match="SIMPLE_RADIAL"):
        load_scene(BRIGHTON / "sparse" / "0", BRIGHTON / "images", distorted="reject")


def test_demo_on_a_fresh_clone_writes_the_small_scene_then_runs(tmp_path, monkeypatch):
    """`giga-orchestrate demo` calls the `demo-scene` and `run` commands as functions: an option
    it leaves out arrives as typer's OptionInfo (truthy), which once sent a fresh clone's demo
    into the 2,000-photo survey path and failed. The run itself is the part stubbed here (the
    pipeline is tested elsewhere); the scene is written for real."""
    from typer.models import OptionInfo

    import orchestrator.cli as cli

    (tmp_path / "configs").mkdir()
    shutil.copy(ROOT / "configs" / "demo.yaml", tmp_path / "configs" / "demo.yaml")
    monkeypatch.setattr(cli, "REPO", tmp_path)
    calls = []
    monkeypatch.setattr(cli, "run", lambda *a, **kw: calls.append((a, kw)))
    r = CliRunner().invoke(app, ["demo", "-q"])
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / ".demo" / "scene" / "demo.json").read_text())
    assert len(list((tmp_path / ".demo" / "scene" / "images").iterdir())) == 37, meta
    ((a, kw),) = calls
    assert a[0] == tmp_path / "configs" / "demo.yaml"
    assert not any(isinstance(v, OptionInfo) for v in [*a, *kw.values()]), kw


def test_held_out_images_by_name(tmp_path):
    """scene.test_images picks the held-out views by name (what the trainer leaves out and eval
    scores); validate lists them; a name the model lacks, a repeated name or a list of every image
    is one line naming the key, exit 2."""
    from core.config import load_config, stage_of
    from core.scene import scene_from_config

    cfg_path = ROOT / "configs" / "brighton_beach.yaml"
    names = ["DJI_0033.JPG", "DJI_0021.JPG"]
    cfg = load_config(cfg_path, overrides=[f"scene.test_images=[{', '.join(names)}]"])
    scene = scene_from_config(cfg, check_images=False)
    held = scene.held_out(cfg.scene)
    assert held == sorted(held) and [scene.cameras[i].name for i in held] == sorted(names)
    every6 = scene.held_out(load_config(cfg_path).scene)  # the shipped split: test_every 6
    assert [scene.cameras[i].name for i in every6] == ["DJI_0018.JPG", "DJI_0024.JPG", "DJI_0030.JPG"]
    assert scene.held_out(load_config(cfg_path, overrides=["scene.test_images=[]"]).scene) == []
    assert stage_of("scene.test_images") == "plan"  # a new split redoes the work
    r = runner.invoke(app, ["validate", str(cfg_path), "--no-decode", "--set", "scene.test_images=[DJI_0027.JPG]"])
    assert r.exit_code == 0 and "held out for evaluation: 1 image (DJI_0027.JPG)" in r.output, r.output
    bad = {
        "[DJI_0027.jpg]": ("scene.test_images", "'DJI_0027.jpg' not in the COLMAP model"),
        "[DJI_0021.JPG, DJI_0021.JPG]": ("scene.test_images", "DJI_0021.JPG more than once"),
        "[" + ", ".join(f"DJI_00{i}.JPG" for i in range(18, 36)) + "]": ("scene.test_images", "every image"),
    }
    for value, needles in bad.items():
        r = runner.invoke(app, ["validate", str(cfg_path), "--no-decode", "--set", f"scene.test_images={value}"])
        assert r.exit_code == 2 and "Traceback" not in r.output and len(r.output.strip().splitlines()) <= 3, r.output
        assert all(n in r.output for n in needles), r.output
    out = tmp_path / "run"  # refused when the scene loads: no run folder
    r = runner.invoke(
        app, ["plan", str(cfg_path), "--set", "scene.test_images=[DJI_0027.jpg]", "--set", f"output={out}"]
    )
    assert r.exit_code == 2 and "scene.test_images" in r.output and not out.exists(), r.output
