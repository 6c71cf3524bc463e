"""``mvstta meta-train --step-sizes`` and ``--task-shift``: what they change, against known answers."""

import json
import re

import pytest
import torch

from mvstta.cli import main
from mvstta.cli.train import task_shifts
from mvstta.data.augment import photometric_shift
from mvstta.models import load_checkpoint

from .adaptation.test_vectorized import LAST, cli_base


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return cli_base(tmp_path_factory.mktemp("meta_cli"))


def _meta(common, base, out, *extra):
    return main(["meta-train", *common, "--init", str(base / "model.pt"), "--out", str(out), "--iters", "2",
                 "--photo-views", "1", "--inner-steps", "2", "--params", LAST, "--beta", "1e-3", *extra])


def _log(out):
    """Per meta-iteration: the outer loss, the photometric loss at theta and after the first step, flattened."""
    return [float(v) for r in (out / "log.csv").read_text().splitlines()[1:] for v in r.split(",")[1:4]]


def test_a_step_size_file_with_alpha_for_every_tensor_is_the_same_run_as_alpha(base, tmp_path):
    common, model_dir = base
    model, _ = load_checkpoint(model_dir / "model.pt")
    names = [n for n, _ in model.named_parameters() if re.search(LAST, n)]
    sizes = tmp_path / "sizes.json"
    sizes.write_text(json.dumps(dict.fromkeys(names, 0.03)))
    assert _meta(common, model_dir, tmp_path / "alpha", "--alpha", "0.03") == 0
    assert _meta(common, model_dir, tmp_path / "file", "--alpha", "1", "--step-sizes", str(sizes)) == 0
    assert _log(tmp_path / "alpha") == pytest.approx(_log(tmp_path / "file"), rel=1e-6)
    a, b = (torch.load(tmp_path / d / "model.pt", weights_only=True) for d in ("alpha", "file"))
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=1e-6, atol=1e-9)
    assert json.loads((tmp_path / "file" / "config.json").read_text())["step_sizes"] == dict.fromkeys(names, 0.03)
    assert b["tta"]["step_sizes"] == dict.fromkeys(names, 0.03)  # what test-time adaptation is told to use
    # the file's step sizes are the ones taken: larger ones lower the photometric loss of the first step further
    sizes.write_text(json.dumps(dict.fromkeys(names, 3.0)))
    assert _meta(common, model_dir, tmp_path / "other", "--alpha", "0.03", "--step-sizes", str(sizes)) == 0
    (start, after), (start_big, after_big) = (_log(tmp_path / d)[1:3] for d in ("alpha", "other"))
    assert start_big == pytest.approx(start, rel=1e-6) and start - after_big > 10 * (start - after) > 0


@pytest.mark.parametrize("content, message", [
    (None, "no such file"),
    ("[1, 2]", "must hold a JSON object {parameter name: step size}, got a list"),
    ("{not json", "not a readable JSON file"),
    ('{"a": -1}', "must be finite and > 0; got {'a': -1}"),
    ('{"no.such.tensor": 0.1}', "names 1 tensors that the inner loop does not adapt .*: no.such.tensor"),
])
def test_bad_step_size_files_are_refused_naming_the_file(base, tmp_path, capsys, content, message):
    common, model_dir = base
    path = tmp_path / "sizes.json"
    if content is not None:
        path.write_text(content)
    assert _meta(common, model_dir, tmp_path / "run", "--step-sizes", str(path)) == 2
    err = capsys.readouterr().err
    assert f"--step-sizes {path}" in err or f"{path}:" in err
    assert re.search(message.replace("[", r"\[").replace("{", r"\{").replace("(", r"\("), err), err


def test_task_shifts_depend_on_the_seed_and_the_samples_place_in_the_run_only():
    imgs = torch.rand(3, 2, 3, 8, 8, generator=torch.Generator().manual_seed(0))
    batch = {"imgs": imgs, "other": 1}
    out = task_shifts(1.0, seed=4)(batch, [10, 11, 12])["imgs"]
    alone = task_shifts(1.0, seed=4)({"imgs": imgs[2:]}, [12])["imgs"]  # another process, or a resumed run
    torch.testing.assert_close(out[2:], alone)
    torch.testing.assert_close(out[1], photometric_shift(imgs[1], torch.Generator().manual_seed(4 * 1_000_003 + 11)))
    assert not torch.allclose(out[0], task_shifts(1.0, seed=5)(batch, [10, 11, 12])["imgs"][0])
    assert task_shifts(1.0, seed=4)(batch, [10, 11, 12])["other"] == 1


def test_task_shift_is_recorded_and_changes_what_the_inner_loop_sees(base, tmp_path, capsys):
    common, model_dir = base
    assert _meta(common, model_dir, tmp_path / "plain", "--alpha", "0.03") == 0
    assert _meta(common, model_dir, tmp_path / "shift", "--alpha", "0.03", "--task-shift", "1") == 0
    assert json.loads((tmp_path / "shift" / "config.json").read_text())["task_shift"] == 1.0
    assert json.loads((tmp_path / "plain" / "config.json").read_text())["task_shift"] is None
    assert _log(tmp_path / "shift")[1] != pytest.approx(_log(tmp_path / "plain")[1], rel=1e-4)
    assert _meta(common, model_dir, tmp_path / "neg", "--task-shift", "-1") == 2
    assert "--task-shift must be a finite number >= 0, got -1.0" in capsys.readouterr().err
