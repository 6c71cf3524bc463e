"""The README's first command: the demo on the shipped checkpoints."""

import json
import subprocess
import sys

import numpy as np
import pytest

from mvstta.models import load_checkpoint, shipped_checkpoint
from mvstta.models.registry import read_checkpoint, tta_config


@pytest.mark.parametrize("name", ["casmvsnet-cpu-baseline", "casmvsnet-cpu-meta"])
def test_shipped_checkpoints_load_safely_and_record_how_they_were_made(name):
    path = shipped_checkpoint(name)
    assert path.stat().st_size < 5 * 2**20
    ck = read_checkpoint(path)  # weights_only=True
    assert ck["backbone"] == "casmvsnet-cpu"
    made_by = ck["config"]["made_by"]
    assert made_by and made_by[-1].startswith("mvstta " + ("meta-train" if name.endswith("meta") else "train"))
    model, _ = load_checkpoint(name)
    assert not model.training
    if name.endswith("meta"):
        assert set(ck["tta"]) >= {"steps", "lr", "top_k", "params"}
        assert tta_config(ck).model_views == ck["config"]["views"]


def test_demo_runs_and_writes_a_figure(tmp_path):
    import imageio.v3 as iio

    res = subprocess.run([sys.executable, "-m", "mvstta.cli", "demo", "--out", str(tmp_path / "demo")],
                         capture_output=True, text=True, timeout=600)  # a hang guard, not a speed check
    assert res.returncode == 0, res.stderr
    assert "Warning" not in res.stderr, res.stderr  # the shipped settings on the shipped scene warn of nothing
    lines = res.stdout.splitlines()
    rows = {line.split()[0]: [float(x) for x in line.split()[1:]] for line in lines
            if line.startswith(("baseline", "MVS-TTA")) and len(line.split()) == 5}
    assert set(rows) == {"baseline", "MVS-TTA"}
    info = json.loads((tmp_path / "demo" / "demo.json").read_text())
    assert info["rows"]["MVS-TTA"]["rel"] == pytest.approx(rows["MVS-TTA"][0], abs=1e-3)
    img = iio.imread(tmp_path / "demo" / "demo.png")
    assert img.ndim == 3 and img.shape[2] in (3, 4) and img.shape[1] >= 1000  # 4 readable columns
    assert np.asarray(img).std() > 10  # not blank
