"""The documentation's code runs as written, and so do the examples."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def _blocks(path):
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


EXCERPT = "# excerpt of "


@pytest.mark.parametrize("path", [p for p in DOCS if _blocks(p)], ids=lambda p: p.name)
def test_doc_code_blocks_run(path):
    for code in _blocks(path):
        if code.startswith(EXCERPT):  # an excerpt must appear verbatim in the file it names (which runs below)
            source = ROOT / code[len(EXCERPT):].split()[0]
            assert code.split("\n", 1)[1] in source.read_text(), f"{path.name}: excerpt differs from {source}"
            continue
        exec(compile(code, str(path), "exec"), {"__name__": "__doc_example__"})


@pytest.mark.parametrize("args", [["custom_adapter.py"], ["casmvsnet_tta.py", "--iters", "3", "--steps", "1"]],
                         ids=lambda a: a[0])
def test_examples_run(args):
    res = subprocess.run([sys.executable, str(ROOT / "examples" / args[0]), *args[1:]], capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    if args[0] == "casmvsnet_tta.py":
        rows = [line.split() for line in res.stdout.splitlines() if line.startswith(("baseline", "MVS-TTA"))]
        assert [r[0] for r in rows] == ["baseline", "MVS-TTA"] and all(len(r) == 4 for r in rows)
    else:  # steps taken, and what adapted: the adapter's recipe, the regulariser of the depth it shows
        assert res.stdout.split()[-2:] == ["3", "['net.regularizers.2']"]


def test_api_page_has_a_two_line_wrap():
    text = (ROOT / "docs" / "api.md").read_text()
    assert "# line 1" in text and "# line 2" in text


def test_wrap_toy_model_example_runs():
    res = subprocess.run([sys.executable, str(ROOT / "examples" / "wrap_toy_model.py"), "--iters", "10",
                          "--test-scenes", "1"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert any(line.startswith("baseline") for line in lines) and any(line.startswith("MVS-TTA") for line in lines)
    values = [float(x) for line in lines if line.startswith(("baseline", "MVS-TTA")) for x in line.split()[1:]]
    assert len(values) == 6 and all(v == v for v in values)


_STAND_IN = '''"""A stand-in for the public cascade-stereo code: its class name, constructor and call contract."""
from mvstta.models import CasMVSNet


class CascadeMVSNet(CasMVSNet):
    def __init__(self, refine=False, ndepths=(48, 32, 8), depth_interals_ratio=(4, 2, 1), share_cr=False,
                 cr_base_chs=(8, 8, 8), grad_method="detach"):
        assert not refine and grad_method == "detach" and not share_cr
        super().__init__(ndepths=(16, 8, 8), interval_ratios=depth_interals_ratio, base_channels=4,
                         cr_base_channels=(4, 4, 4))
'''


def test_public_casmvsnet_example_runs_against_a_stand_in_checkout(tmp_path):
    import torch

    models = tmp_path / "repo" / "CasMVSNet" / "models"
    models.mkdir(parents=True)
    (models / "__init__.py").write_text(_STAND_IN)
    from mvstta.cli import main

    assert main(["synth", "--out", str(tmp_path / "data"), "--presets", "lighting", "--scenes", "1", "--views", "5",
                 "--size", "64", "96", "--seed", "7"]) == 0
    sys.path.insert(0, str(tmp_path / "repo" / "CasMVSNet"))
    try:  # a checkpoint as the public train.py saves it
        from models import CascadeMVSNet

        torch.save({"epoch": 1, "model": CascadeMVSNet().state_dict(), "optimizer": {}}, tmp_path / "pub.ckpt")
    finally:
        sys.path.remove(str(tmp_path / "repo" / "CasMVSNet"))
        sys.modules.pop("models", None)
    res = subprocess.run([sys.executable, str(ROOT / "examples" / "public_casmvsnet.py"), "--repo",
                          str(tmp_path / "repo"), "--data", str(tmp_path / "data"), "--checkpoint",
                          str(tmp_path / "pub.ckpt"), "--views", "3", "--photo-views", "1", "--num-depth", "32",
                          "--samples", "1"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    rows = [line.split() for line in res.stdout.splitlines() if line.startswith(("public", "+ MVS-TTA"))]
    assert len(rows) == 2 and all(float(x) == float(x) for r in rows for x in r[-3:])


_GEO_STAND_IN = f'''"""A stand-in for the public GeoMVSNet code: its class and constructor over the tests'
stand-in with the public call and output contract."""
import sys

sys.path.insert(0, {str(ROOT)!r})
from tests.adapters.test_geomvsnet import GeoStandIn


class GeoMVSNet(GeoStandIn):
    def __init__(self, levels, hypo_plane_num_stages, depth_interal_ratio_stages, feat_base_channel,
                 reg_base_channel, group_cor_dim_stages):
        assert levels == 4
        super().__init__(planes=hypo_plane_num_stages[0])
'''


def test_public_geomvsnet_example_runs_against_a_stand_in_checkout(tmp_path):
    models = tmp_path / "repo" / "models"
    models.mkdir(parents=True)
    (models / "__init__.py").write_text("")
    (models / "geomvsnet.py").write_text(_GEO_STAND_IN)
    from mvstta.cli import main

    assert main(["synth", "--out", str(tmp_path / "data"), "--presets", "lighting", "--scenes", "1", "--views", "5",
                 "--size", "64", "128", "--seed", "7"]) == 0
    res = subprocess.run([sys.executable, str(ROOT / "examples" / "public_geomvsnet.py"), "--repo",
                          str(tmp_path / "repo"), "--data", str(tmp_path / "data"), "--views", "3",
                          "--photo-views", "1", "--num-depth", "32", "--samples", "1"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    rows = [line.split() for line in res.stdout.splitlines() if line.startswith(("public", "+ MVS-TTA"))]
    assert len(rows) == 2 and all(float(x) == float(x) for r in rows for x in r[-3:])


#: where a user reads how to wrap a model: each call there uses the defaults, or says why it does not
RECIPE_PLACES = [ROOT / "README.md", ROOT / "docs" / "api.md", ROOT / "docs" / "public_models.md",
                 ROOT / "docs" / "adapters.md", ROOT / "src" / "mvstta" / "__init__.py",
                 ROOT / "src" / "mvstta" / "cli" / "demo.py", *sorted((ROOT / "examples").glob("*.py"))]
WHY = "# not the default:"


def _code(path):
    """``(first line number, code)`` of the code a user copies: fenced blocks of a page, the whole of a source."""
    text = path.read_text()
    if path.suffix != ".md":
        return [(1, text)]
    return [(text[: m.start(1)].count("\n") + 1, m.group(1)) for m in re.finditer(r"```\w*\n(.*?)```", text, re.S)]


def _calls(code):
    """``(offset, call text with its lines' comments)`` of every TTAWrapper(...), TTAWrapper.from_checkpoint(...)
    and TTAConfig(...) call in ``code``."""
    for m in re.finditer(r"\b(TTAWrapper(\.from_checkpoint)?|TTAConfig)\(", code):
        depth, i = 1, m.end()
        while depth and i < len(code):
            depth += {"(": 1, ")": -1}.get(code[i], 0)
            i += 1
        end = code.find("\n", i)
        yield m.start(), code[code.rfind("\n", 0, m.start()) + 1: len(code) if end < 0 else end]


def test_every_place_that_shows_the_two_lines_uses_the_defaults_or_says_why():
    import dataclasses

    from mvstta import TTAConfig

    fields = {f.name for f in dataclasses.fields(TTAConfig)}
    bad, seen = [], 0
    for path in RECIPE_PLACES:
        for first, code in _code(path):
            for offset, call in _calls(code):
                seen += 1
                bare = re.sub(r"#.*", "", call)
                given = sorted(set(re.findall(r"\b(\w+)\s*=(?!=)", bare)) & fields)
                if given and WHY not in call:
                    bad.append(f"{path.relative_to(ROOT)}:{first + code[:offset].count(chr(10))} sets {given}")
    assert seen >= 8, "the two lines are shown in these places"
    assert not bad, "settings that differ from the defaults without '" + WHY + " <why>' beside them:\n" + \
        "\n".join(bad)


def test_the_documentation_site_builds_without_a_warning(tmp_path):
    """mkdocs (material, mkdocstrings) in strict mode: a broken link, a page missing from the navigation's
    targets or a docstring the reference cannot render fails the build."""
    res = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file",
                          str(ROOT / "mkdocs.yml"), "--site-dir", str(tmp_path / "site")], capture_output=True,
                         text=True, timeout=600, env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "site" / "reference" / "index.html").is_file()
    assert "TTAWrapper" in (tmp_path / "site" / "reference" / "index.html").read_text()
