"""mvstta tune: the rule by hand, and the command end to end on tiny data (table, chosen recipe in a copy of the
checkpoint, resume)."""

import json

import pytest

from mvstta import TTAConfig, TTAWrapper
from mvstta.cli import main
from mvstta.cli.tune import CANDIDATES, PLAIN, STORED, candidates, choose, score
from mvstta.models.registry import read_checkpoint, tta_config


def run(*argv):
    return main([str(a) for a in argv])


def _result(rels: dict[str, list[float]], seconds: float) -> dict:
    """An eval result: every sample takes ``seconds`` but the first, which takes 10 times as long."""
    samples = [{"scene": s, "ref_view": i, "rel": r, "seconds": seconds} for s, rs in rels.items()
               for i, r in enumerate(rs)]
    samples[0]["seconds"] *= 10  # the first call's one-time work: the median does not see it
    return {"samples": samples}


def test_the_rule_by_hand():
    nan = float("nan")
    plain = {"a": [0.10, 0.10], "b": [0.20, nan], "c": [0.3], "d": [0.4], "e": [0.5]}
    results = {
        PLAIN: _result(plain, 1.0),
        "x": _result({"a": [0.07, 0.09], "b": [0.19, nan], "c": [0.29], "d": [0.39], "e": [0.49]}, 1.5),
        "y": _result({"a": [0.05, 0.05], "b": [0.21, 0.21], "c": [0.3], "d": [0.4], "e": [0.5]}, 1.2),
        "w": _result({"a": [0.0, 0.0], "b": [0.1], "c": [0.2], "d": [0.3], "e": [0.51]}, 1.2),  # e worse
        "z": _result({"a": [0.0, 0.0], "b": [0.05], "c": [0.15], "d": [0.25], "e": [0.35]}, 2.5),  # too slow
    }
    rows = {r["name"]: r for r in score(results, max_cost=2.0)}
    # x: a -0.02 (its NaN-free samples), b -0.01 (NaN: no valid ground truth), c, d, e -0.01
    assert rows["x"]["rel"] == pytest.approx((0.08 + 0.19 + 0.29 + 0.39 + 0.49) / 5)
    assert rows["x"]["delta"] == pytest.approx(-0.012)
    assert rows["x"]["interval"] == pytest.approx([-0.016, -0.010])  # every resample's mean within [-0.02, -0.01]
    assert rows["x"]["worst_scene_delta"] == pytest.approx(-0.01) and rows["x"]["cost"] == pytest.approx(1.5)
    assert rows["x"]["qualifies"] and not rows[PLAIN]["qualifies"]
    assert not rows["y"]["qualifies"] and rows["y"]["why_not"].startswith("gain within the spread")
    assert rows["w"]["qualifies"] and rows["w"]["scenes_worse"] == 1  # one scene worse, the gain beyond the spread
    assert not rows["z"]["qualifies"] and rows["z"]["why_not"] == "2.50x plain inference > 2x"
    assert choose(list(rows.values())) == "w"  # z has the lowest rel but costs too much
    strict = {r["name"]: r for r in score(results, max_cost=2.0, every_scene=True)}
    assert strict["w"]["why_not"] == "1 scene(s) worse in mean (e)" and choose(list(strict.values())) == "x"
    assert choose([rows[PLAIN], rows["y"], rows["z"]]) == PLAIN  # none qualifies: no adaptation


def test_a_candidate_costing_exactly_the_bound_qualifies():
    """"At most max_cost times plain inference": 2.0x with max_cost 2 is admitted, 2.0x with 1.99 is not."""
    results = {PLAIN: _result({"a": [0.10], "b": [0.20]}, 1.0), "x": _result({"a": [0.05], "b": [0.15]}, 2.0)}
    assert {r["name"]: r for r in score(results, max_cost=2.0)}["x"]["qualifies"]
    assert not {r["name"]: r for r in score(results, max_cost=1.99)}["x"]["qualifies"]


def test_the_candidates_are_the_documented_set_with_the_data_views():
    base = TTAConfig(model_views=3, photo_views=1, top_k=2)
    got = candidates(None, base)
    assert list(got) == [PLAIN, *CANDIDATES]
    assert got["default"] == TTAConfig(model_views=3, photo_views=1, top_k=2)
    assert got["1 step"].steps == 1 and got["half-resolution steps"].adapt_scale == 0.5 and got[PLAIN].steps == 0
    assert STORED not in candidates(got["2 steps"], base)  # a stored setting equal to a candidate is scored once
    assert candidates(TTAConfig(steps=4, model_views=3), base)[STORED].steps == 4


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("tune")
    assert run("synth", "--out", root / "train", "--presets", "train", "--scenes", "2", "--views", "4",
               "--size", "32", "40", "--seed", "10") == 0
    assert run("synth", "--out", root / "val", "--presets", "lighting", "noisy", "--scenes", "1", "--views", "4",
               "--size", "32", "40", "--seed", "5000") == 0
    assert run("train", "--data", root / "train", "--out", root / "run", "--iters", "4", "--backbone", "tiny",
               "--batch-size", "2", "--views", "3", "--num-depth", "32") == 0
    return root


def test_tune_scores_every_candidate_stores_the_chosen_recipe_and_resumes(trained, tmp_path, capsys):
    out = tmp_path / "tuned"
    argv = ["tune", "--data", trained / "val", "--checkpoint", trained / "run" / "model.pt", "--out", out,
            "--views", "3", "--photo-views", "1", "--num-depth", "32", "--refs", "0", "1"]
    assert run(*argv) == 0
    captured = capsys.readouterr()
    n = 1 + len(CANDIDATES)  # plain inference and each candidate
    assert "| candidate | mean rel |" in captured.out and f"tune: [{n}/{n}]" in captured.err
    res = json.loads((out / "tune.json").read_text())
    assert [r["name"] for r in res["rows"]] == [PLAIN, *CANDIDATES]
    assert all(r["scenes"] == 2 for r in res["rows"])  # one scene per domain, every one scored
    chosen = res["chosen"]
    assert chosen == choose(res["rows"])
    # the copy holds the same weights and the chosen recipe; the wrapper built from it adapts with that recipe
    ck, original = read_checkpoint(out / "model.pt"), read_checkpoint(trained / "run" / "model.pt")
    assert ck["model_sha256"] == original["model_sha256"] and ck["backbone"] == "tiny"
    assert tta_config(ck) == TTAConfig.from_dict(res["candidates"][chosen])
    assert TTAWrapper.from_checkpoint(out / "model.pt").config.steps == tta_config(ck).steps
    assert (out / "tune.md").read_text().count("\n| ") == 1 + len(res["rows"])
    # the size of the validation images is stored with the recipe (as the model saw them: the synthetic 32x40
    # cropped to a multiple of 32)
    assert ck["tuned_on"] == res["tuned_on"] == {"data": str((trained / "val").resolve()), "image_sizes": [[32, 32]]}
    assert "32x32" in (out / "tune.md").read_text()
    # a second run needs --resume or --overwrite; with --resume every candidate is read back, not run again
    assert run(*argv) == 2
    assert "--resume" in capsys.readouterr().err
    assert run(*argv, "--resume") == 0
    again = json.loads((out / "tune.json").read_text())
    assert again["rows"] == res["rows"] and again["chosen"] == chosen


def test_tune_on_one_scene_is_refused_before_any_pass(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path / "val"), "--presets", "lighting", "--scenes", "1", "--views", "4",
                 "--size", "32", "40", "--seed", "50"]) == 0
    assert main(["tune", "--data", str(tmp_path / "val"), "--checkpoint", "casmvsnet-cpu-baseline", "--out",
                 str(tmp_path / "t"), "--views", "3", "--num-depth", "32"]) == 2
    err = capsys.readouterr().err
    assert "holds 1 scene(s) (lighting_00050): tune's rule reads the spread" in err and "tune: [" not in err
    assert not (tmp_path / "t" / "model.pt").exists()


def test_eval_says_once_when_it_serves_images_of_another_size_than_tune_chose_on(trained, tmp_path):
    import warnings

    from mvstta._checkpoint import write_checkpoint

    ck = read_checkpoint(trained / "run" / "model.pt")
    state = {k: v for k, v in ck.items() if k not in ("format", "model_sha256")}
    argv = ["eval", "--data", trained / "val", "--views", "3", "--photo-views", "1", "--num-depth", "32",
            "--no-files", "--tta-steps", "0"]
    said = {}
    for name, sizes in (("same", [[32, 32]]), ("other", [[96, 128], [64, 80]]), ("crop", [[32, 36]])):
        write_checkpoint(tmp_path / f"{name}.pt", {**state, "tuned_on": {"data": "VAL", "image_sizes": sizes}})
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert run(*argv, "--checkpoint", tmp_path / f"{name}.pt", "--out", tmp_path / name) == 0
        said[name] = [str(w.message) for w in caught if "mvstta tune" in str(w.message)]
    # 32x32 within 20 % of 32x36 on each side; 4 samples served at another size, one warning
    assert said["same"] == said["crop"] == []
    assert len(said["other"]) == 1 and "validation images of 64x80, 96x128 (VAL)" in said["other"][0]
    assert "is 32x32: the choice may not hold at another size" in said["other"][0]
    rows = json.loads((tmp_path / "same" / "metrics.json").read_text())["samples"]
    assert {(r["height"], r["width"]) for r in rows} == {(32, 32)}
