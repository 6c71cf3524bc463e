"""The pure parts of ``benchmarks/recipe.py`` (docs/records/recipe.md) on hand-worked rows: its statistics, the
sentences that say where the two lines gain nothing, and the record of the setting each cell was measured with."""

import argparse
import types

import pytest

from ._toys import benchmark_module

DOMAINS = ["weak_texture", "lighting", "outdoor", "noisy"]


def _rows(deltas, plain=10.0, scenes=2, per_scene=2):
    """``{domain: [sample rows]}``: every sample's plain rel ``plain``, its adapted rel ``plain + deltas[domain]``;
    plain inference 1 s, the wrapper 2 s (3 s on the very first sample); 3 steps kept, a rejection on odd samples."""
    out = {}
    i = 0
    for d in DOMAINS:
        out[d] = []
        for s in range(scenes):
            for ref in range(per_scene):
                out[d].append({"scene": f"{d}_{s}", "ref_view": ref, "plain": {"rel": plain, "seconds": 1.0},
                               "adapted": {"rel": plain + deltas[d], "seconds": 3.0 if i == 0 else 2.0, "steps": 3,
                                           "rejected": i % 2, "skipped": 0}})
                i += 1
    return {d: {"samples": v} for d, v in out.items()}


def test_a_summary_by_hand():
    recipe = benchmark_module("recipe")
    s = recipe.summary(_rows({"weak_texture": -1.0, "lighting": -1.0, "outdoor": -1.0, "noisy": 0.5}))
    assert s["plain"] == pytest.approx(10.0)
    assert s["adapted"] == pytest.approx(10.0 - 0.625)  # the mean of the four domains' means
    assert s["ratio"] == pytest.approx(9.375 / 10.0)
    m, lo, hi = s["change"]  # per-scene changes: six of -1, two of +0.5
    assert m == pytest.approx(-0.625) and lo <= m <= hi < 0
    assert s["domains"]["noisy"] == pytest.approx((0.5, 0.5, 0.5))
    assert s["domains"]["lighting"] == pytest.approx((-1.0, -1.0, -1.0))
    assert s["time_ratio"] == pytest.approx(33.0 / 16.0)  # sum of seconds over the plain pass's
    assert s["median_ratio"] == pytest.approx(2.0)
    assert s["plain_seconds"] == pytest.approx(1.0)
    assert (s["steps"], s["rejected"]) == (pytest.approx(3.0), pytest.approx(0.5))
    assert (s["samples"], s["scenes"]) == (16, 8)


def test_the_page_says_where_the_two_lines_gain_nothing():
    recipe = benchmark_module("recipe")
    helped = recipe.summary(_rows(dict.fromkeys(DOMAINS, -1.0)))
    one_worse = recipe.summary(_rows({"weak_texture": -1.0, "lighting": -1.0, "outdoor": -1.0, "noisy": 0.5}))
    nothing = recipe.summary(_rows(dict.fromkeys(DOMAINS, 0.1)))
    assert recipe.verdicts({}) == []
    assert recipe.verdicts({("meta", "test", "96x128"): helped}) == [
        "Every row gains at every split and size, with the interval below zero, and no domain is worse in mean."]
    assert recipe.verdicts({("meta", "test", "96x128"): one_worse}) == [
        "`meta`, test, 96×128: worse in mean on noisy +0.500."]
    lines = recipe.verdicts({("meta", "test", "96x128"): helped, ("meta", "test", "192x256"): nothing,
                             ("supervised", "test", "192x256"): nothing})
    assert lines[0] == "`meta`, test, 192×256: **no gain** (Δ 0.100 [0.100, 0.100])."
    assert "`meta`, test, 192×256: worse in mean on weak_texture +0.100, lighting +0.100, outdoor +0.100, " \
           "noisy +0.100." in lines
    # a row, split or size is named when it gains in none of its cells: the supervised row and the large size
    assert "The row `supervised` gains nothing in any of its 1 cells." in lines
    assert "The size `192x256` gains nothing in any of its 2 cells." in lines
    assert not any("`meta` gains" in v or "`test`" in v or "`96x128`" in v for v in lines)


def test_the_table_marks_a_domain_worse_in_mean():
    recipe = benchmark_module("recipe")
    s = recipe.summary(_rows({"weak_texture": -1.0, "lighting": -1.0, "outdoor": -1.0, "noisy": 0.5}))
    header, rule, row = recipe.table("test", {("meta", "test", "96x128"): s}, ["meta", "supervised"],
                                     ["96x128", "192x256"])
    assert header.count("|") == rule.count("|") == row.count("|")
    assert row.startswith("| meta | 96×128 | 10.000 | 9.375 | -0.625 [")
    assert "| **0.500 [0.500, 0.500]** | noisy | 2.06 (2.00) | 1.000 | 3.00 / 0.50 |" in row


def test_the_setting_of_each_cell_is_recorded_with_what_the_first_call_resolved():
    recipe = benchmark_module("recipe")
    before = {"steps": 3, "lr": 1.0, "params": "auto", "photo_stages": "auto", "model_views": None,
              "photo_views": 0, "guard": True, "max_step": 0.006}
    after = {**before, "params": ["cost_regularization.0"], "photo_stages": ["stage1"]}
    assert recipe.resolved(before, after) == {"params": ("auto", ["cost_regularization.0"]),
                                              "photo_stages": ("auto", ["stage1"])}
    cell = {"config_before_call": before, "config": after, "views": 3, "plain_is_steps0": True}
    lines = recipe.settings_lines("meta", [cell, dict(cell)])
    assert lines[0].startswith("* `meta` (2 cells): 3 guarded steps, lr 1, each step at most 0.006 of its "
                               "tensor's norm, parameters `['cost_regularization.0']`, photometric loss of stage1's "
                               "depth over 3 + 0 views; resolved at the first call: `params` 'auto' → ")
    assert lines[0].endswith("the model sees 3; plain inference equal to the wrapper at `steps=0` to the bit: yes.")
    assert '"params": ["cost_regularization.0"]' in lines[2]
    # cells measured with two settings (the defaults changed between a killed run and its resumption): said so
    other = {**cell, "config": {**after, "steps": 2}, "plain_is_steps0": False}
    lines = recipe.settings_lines("meta", [cell, other])
    assert lines[0] == ("**`meta`'s cells were measured with 2 different settings** (the defaults changed during "
                        "the run?):")
    assert sum(v.startswith("* `meta` (1 cells)") for v in lines) == 2
    assert lines[-4].endswith("to the bit: NO.")


def test_views_order_sizes_and_the_expected_time():
    recipe = benchmark_module("recipe")
    stored = types.SimpleNamespace(model_views=3, photo_views=2)
    assert recipe.given_views(stored, True, 3) == (3, 2)  # a stored setting: its model_views + photo_views
    assert recipe.given_views(stored, False, 4) == (4, 0)  # the two lines: what they are given
    assert recipe.given_views(types.SimpleNamespace(model_views=None, photo_views=2), True, 5) == (5, 2)
    assert [recipe.order(i) for i in range(3)] == [("plain", "adapted"), ("adapted", "plain"), ("plain", "adapted")]
    assert recipe.parse_size("96x128") == (96, 128)
    with pytest.raises(argparse.ArgumentTypeError, match="HxW"):
        recipe.parse_size("96-128")
    # 8 samples (0.14 + 0.25 s each) and 4 cells' untimed first pairs (2 x 0.14 + 0.25 s): one row, split, size
    assert recipe.expected_minutes(1, 1, [(96, 128)], 8) == pytest.approx((8 * 0.39 + 4 * 0.53) / 60)
    assert recipe.expected_minutes(3, 2, [(48, 64)], 8) == pytest.approx(
        recipe.expected_minutes(3, 2, [(96, 128)], 8) / 4)  # a size without a measured time: scaled by pixels


def test_the_two_lines_carry_nothing_but_the_librarys_defaults():
    recipe = benchmark_module("recipe")
    from mvstta import PhotometricConsistencyLoss, TTAWrapper
    from mvstta.models import TinyMVSNet

    tta, backbone = recipe.wrapper("casmvsnet-cpu-baseline", False)
    assert backbone == "casmvsnet-cpu"
    assert tta.config == TTAWrapper(TinyMVSNet().eval(), PhotometricConsistencyLoss()).config
    stored, _ = recipe.wrapper("casmvsnet-cpu-meta", True)
    assert stored.config == TTAWrapper.from_checkpoint("casmvsnet-cpu-meta").config


def _cell(change, ratio, worse=None):
    """A hand-made summary: mean change ``change``, every domain ``change`` but ``worse`` (+0.1), ``ratio`` × plain."""
    domains = {d: ((0.1 if d == worse else change),) * 3 for d in DOMAINS}
    return {"change": (change, change - 0.1, change + 0.1), "time_ratio": ratio, "domains": domains}


def test_the_single_stage_rule_takes_the_cheapest_candidate_that_keeps_the_gain_by_hand():
    recipe = benchmark_module("recipe")
    sizes = ["96x128", "192x256"]
    table = {"mvs-all": (-1.0, 8.0), "mvs-supervised": (-0.95, 5.0), "mvs-half": (-0.92, 1.9),
             "mvs-half-2": (-0.85, 1.5), "mvs-1": (-0.95, 1.8)}
    summaries = {(r, "val3", z): _cell(*table[r]) for r in table for z in sizes}
    choice, lines = recipe.choose_single_stage(summaries, sizes)
    assert choice == "mvs-1"  # mvs-half-2 is cheaper but keeps 85 % < 90 %; mvs-half costs more than mvs-1
    assert any(line.startswith("`mvs-half-2`") and "85% of full adaptation's gain at 96x128" in line for line in lines)
    assert any(line.startswith("`mvs-supervised`") and "5.00× plain at 96x128" in line for line in lines)
    summaries[("mvs-1", "val3", "192x256")] = _cell(-0.95, 1.8, worse="noisy")  # a domain worse: it fails
    assert recipe.choose_single_stage(summaries, sizes)[0] == "mvs-half"
    del summaries[("mvs-all", "val3", "96x128")]  # the reference missing: no choice
    assert recipe.choose_single_stage(summaries, sizes)[0] is None


def test_public_speed_variants_are_named_json_objects_of_wrapper_keywords():
    speed = benchmark_module("public_speed")
    assert speed.variant('fwd={"runtime": {"onednn_forward": true}, "steps": 1}') == (
        "fwd", {"runtime": {"onednn_forward": True}, "steps": 1})
    for bad, said in [("fwd", "give NAME=JSON"), ("={}", "give NAME=JSON"), ("a=[1]", "give NAME=JSON"),
                      ("a={steps: 1}", "is not JSON"), ("whole={}", "names a column already")]:
        with pytest.raises(argparse.ArgumentTypeError, match=said):
            speed.variant(bad)


def test_a_pages_first_sentence_gives_the_timed_minutes_of_its_cells_or_leaves_them_out(monkeypatch):
    import platform
    import sys

    recipe = benchmark_module("recipe")
    monkeypatch.setattr(sys, "argv", ["x.py", "--work", "/w", "--page-only"])
    cells = {("a", "val3", "96x128"): {"noisy": {"samples": [{"plain": {"seconds": 60.0}, "adapted": {"seconds": 120.0}}
                                                            ] * 2}}}
    said = recipe.generated("x.py", cells, 90.0)
    assert said.startswith("Generated by `python benchmarks/x.py --work /w` on ")
    assert said.endswith("(6 min of timed calls; 2 min in this run, cached cells are reused).")  # 2 x 180 s; 90 s
    bare = recipe.generated("x.py", cells, 90.0, minutes=False)
    assert said.startswith(bare) and "timed" not in bare and bare.endswith(platform.python_version())
