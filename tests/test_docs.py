"""The front door stays what it is: a short README with the two commands first, a configuration
reference that matches the schema and names every key a run saves, benchmarks that tests do not
import."""

import re
import subprocess
import sys

import yaml
from conftest import ROOT


def test_readme_is_short_and_starts_with_the_two_commands():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 300
    head = "\n".join(lines[:8])
    assert "make demo" in head and "make test" in head
    for link in re.findall(r"\]\((docs/[^)#]+)", "\n".join(lines)):  # every docs/ link resolves
        assert (ROOT / link).is_file(), link


def test_configuration_doc_is_generated_from_the_schema():
    """The committed docs/configuration.md is what scripts/config_docs.py writes now."""
    r = subprocess.run([sys.executable, "scripts/config_docs.py", "--check"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_every_key_of_a_saved_config_is_documented(tmp_path):
    from core.config import load_config, save_config

    y = tmp_path / "s.yaml"
    y.write_text(yaml.safe_dump({"scene": {"colmap": "m", "images": "i"}}))
    save_config(load_config(y), tmp_path / "config.yaml")
    saved = yaml.safe_load((tmp_path / "config.yaml").read_text())

    def keys(d, pre=""):
        for k, v in d.items():
            yield from keys(v, f"{pre}{k}.") if isinstance(v, dict) else [pre + k]

    doc = (ROOT / "docs" / "configuration.md").read_text()
    missing = [k for k in keys(saved) if f"`{k}`" not in doc]
    assert len(list(keys(saved))) > 60 and not missing


def test_no_test_imports_the_benchmarks():
    pat = re.compile(r"^\s*(from bench[. ]|import bench\b)", re.M)
    offenders = [p.name for p in (ROOT / "tests").glob("*.py") if pat.search(p.read_text())]
    assert not offenders


def test_images_kept_in_git_outside_the_test_data_are_few():
    """Pictures belong where docs/ shows them, not in bench/results: at most 5 MB outside tests/data."""
    import pytest

    r = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True)
    if r.returncode != 0:
        pytest.skip("not a git checkout")
    files = [f for f in r.stdout.decode().split("\0") if f.lower().endswith((".png", ".jpg", ".jpeg"))]
    size = sum((ROOT / f).stat().st_size for f in files if not f.startswith("tests/data/") and (ROOT / f).is_file())
    assert size <= 5 * 2**20
