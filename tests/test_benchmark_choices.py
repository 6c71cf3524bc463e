"""The rules by which the benchmarks choose the shipped settings, on hand-worked results.

``benchmarks/domain_families.py`` (step size and bound, ``domain_sweep.py --ship``) and ``benchmarks/speed.py``
(the cheapest setting that keeps the gain, ``speed.py --ship``) decide what the shipped checkpoint carries; a rule
that picked the wrong row would ship it silently.
"""

import pytest

from ._toys import benchmark_module

DOMAINS = ["weak_texture", "lighting", "outdoor", "noisy"]
SCENES = 6


def _rows(deltas_by_domain, base=10.0):
    """``{domain: [{"scene", "rel"}]}`` with rel = base + the scene's delta."""
    return {d: [{"scene": f"{d}_{i}", "rel": base + v} for i, v in enumerate(deltas)]
            for d, deltas in deltas_by_domain.items()}


def _same(delta):
    return {d: [delta] * SCENES for d in DOMAINS}


def test_domain_sweep_interval_rule_wants_every_domain_clear_at_every_alpha():
    dom = benchmark_module("domain_families")
    spread = [-5.0, 0.5, 0.5, 0.5, 0.5, 0.5]  # mean -0.33: not worse in mean, but the interval reaches above 0
    risky = {**_same(-3.0), "noisy": spread}
    results = {("val", "meta", "none", None): _rows(_same(0.0))}
    cells = []
    for fam, alpha, deltas in [
        ("clear", 0.1, _same(-1.0)), ("clear", 1.0, _same(-1.5)),       # every domain clearly helped
        ("risky", 0.1, risky), ("risky", 1.0, risky),                   # lower mean, one domain uncertain
        ("harmful", 0.1, _same(-4.0)), ("harmful", 1.0, {**_same(-4.0), "outdoor": [0.2] * SCENES}),
        ("partial", 0.1, _same(-2.0)),                                  # clear, but not measured at alpha 1
    ]:
        results["val", "meta", fam, alpha] = _rows(deltas)
        cells.append((fam, alpha))
    # the harmful family makes a domain worse at one alpha: out at every alpha, under both rules
    assert dom.choose(results, cells, "val", "mean") == ("risky", 0.1)
    assert dom.choose(results, cells, "val", "interval", [0.1, 1.0]) == ("clear", 1.0)
    # no family clear at every alpha: the interval rule falls back to the mean rule
    without = [c for c in cells if c[0] != "clear"]
    assert dom.choose(results, without, "val", "interval", [0.1, 1.0]) == ("risky", 0.1)


def test_speed_rule_takes_the_cheapest_setting_keeping_90_percent_of_the_full_gain_at_every_size():
    speed = benchmark_module("speed")

    def size(gains, seconds):
        """Rows of one size: every setting's per-scene change and its seconds (plain takes 1 s)."""
        rows = {}
        for d in DOMAINS:
            rows[d] = []
            for i in range(SCENES):
                row = {"scene": f"{d}_{i}", "plain": {"rel": 10.0, "seconds": 1.0}}
                for name, g in gains.items():
                    row[name] = {"rel": 10.0 + g, "seconds": seconds[name]}
                rows[d].append(row)
        return rows

    names = ["1", "0.5", "coarse 2", "coarse 6"]
    small = size({"1": -1.0, "0.5": -0.95, "coarse 2": -0.95, "coarse 6": -1.1},
                 {"1": 10.0, "0.5": 3.0, "coarse 2": 2.0, "coarse 6": 3.5})
    large = size({"1": -2.0, "0.5": -1.5, "coarse 2": -1.9, "coarse 6": -2.2},
                 {"1": 12.0, "0.5": 3.2, "coarse 2": 2.0, "coarse 6": 3.3})
    # 0.5 keeps 95 % at the small size but 75 % at the large one; coarse 2 keeps 95 % at both and is cheapest
    assert speed.choose([small, large], names) == "coarse 2"
    assert speed.choose([small, large], ["1", "0.5", "coarse 6"]) == "coarse 6"
    # nothing keeps 90 %: full resolution
    assert speed.choose([small, large], ["1", "0.5"]) == "1"
    assert speed.time_ratio(large, "coarse 2") == pytest.approx(2.0)


def test_speed_variant_names_give_the_fields_they_change_with_their_types():
    page = benchmark_module("speed_page")
    assert page.overrides("shipped") == {}
    assert page.overrides("shipped, steps=3, max_step=0.006, onednn_backward=True") == {
        "steps": 3, "max_step": 0.006, "onednn_backward": True}
    assert page.overrides("shipped, onednn_backward=False") == {"onednn_backward": False}
    assert page.overrides(r"shipped, params=^cost_regularization\.0\.prob\.") == {
        "params": r"^cost_regularization\.0\.prob\."}
    # the parsed variant is what the wrapper takes: a boolean option given as text would be refused
    from mvstta import TTAWrapper
    from mvstta.models import CasMVSNet

    variant = page.overrides("shipped, steps=2, onednn_backward=False")
    kwargs = benchmark_module("adaptation_page").wrapper_kwargs(variant)
    tta = TTAWrapper(CasMVSNet(), **kwargs)
    assert tta.runtime.onednn_backward is False and tta.config.steps == 2


def test_a_settings_words_say_where_its_backward_passes_run():
    from mvstta import Runtime, TTAConfig

    page = benchmark_module("adaptation_page")
    cfg = TTAConfig(steps=3, lr=1.0, max_step=0.006, params=r"^cost_regularization\.0\.", photo_stages=["stage1"],
                    model_views=3, photo_views=2)
    words = ("3 guarded steps, lr 1, each step at most 0.006 of its tensor's norm, parameters "
             r"`^cost_regularization\.0\.`, photometric loss of stage1's depth over 3 + 2 views")
    assert page.describe(cfg) == words
    assert page.describe(cfg, {"onednn_backward": False}) == words
    assert page.describe(cfg, {"onednn_backward": True}) == words + ", the 3-D convolutions' backward passes on oneDNN"
    before = Runtime(onednn_forward=False)  # a Runtime as its dict
    assert page.describe(cfg, before) == page.describe(cfg, {"onednn_backward": True})
    assert page.setting_key(cfg, before) == page.setting_key(cfg, {"onednn_backward": True, "onednn_forward": False})
    assert page.setting_key(cfg, Runtime()) != page.setting_key(cfg, before)  # today's default: a key of its own


def test_a_cached_shipped_pass_is_read_back_under_the_name_asked_for_and_only_for_its_own_setting():
    speed = benchmark_module("speed")
    cfg = {"steps": 3, "max_step": 0.006}
    rows = [{"scene": "noisy_0", "shipped, steps=3": {"rel": 1.0, "config": cfg}}]
    assert speed.renamed(rows, "shipped", cfg) == [{"scene": "noisy_0", "shipped": {"rel": 1.0, "config": cfg}}]
    with pytest.raises(ValueError, match="noisy_0.*measured with"):
        speed.renamed(rows, "shipped", {**cfg, "steps": 6})


def test_the_shipped_ratio_from_pass_to_pass_by_hand():
    """The pass above: 3 s against 2 s of plain inference over two domains (1.50); two further passes 1.2 and 1.9:
    median 1.50 of the three, range 1.20-1.90."""
    page = benchmark_module("speed_page")
    results = {((96, 128), "test"): {
        "a": [{"plain": {"seconds": 9.0}, "shipped": {"seconds": 1.0, "plain_seconds": 0.5}}],
        "b": [{"plain": {"seconds": 9.0}, "shipped": {"seconds": 2.0, "plain_seconds": 1.5}}]}}
    lines = page.repeat_table(results, {((96, 128), "test"): [1.2, 1.9]})
    assert "`--repeat-shipped 2`" in lines[0]
    assert lines[-1] == "| 96×128 | test | 1.50 | 1.20, 1.90 | 1.50 (1.20–1.90) |"


def _domains(*per_domain):
    """Results by shifted domain, one row per scene with the given rel values."""
    shifted = benchmark_module("adaptation_page").SHIFTED
    return {p: [{"scene": f"{p}_{i}", "ref_view": 0, "rel": v} for i, v in enumerate(vals)]
            for p, vals in zip(shifted, per_domain)}


def test_meta_study_chooses_the_clear_best_candidate_and_ships_only_a_gain_of_five_percent_everywhere():
    study = benchmark_module("meta_study")
    reference = _domains(*[[10.0, 10.0, 10.0]] * 4)
    clear = _domains(*[[9.0, 9.0, 9.0]] * 4)  # 10 % lower on every scene
    mixed = _domains(*[[7.0, 12.0, 10.5]] * 4)  # lower in mean, but the interval reaches zero
    slight = _domains(*[[9.8, 9.8, 9.8]] * 4)  # 2 % lower on every scene
    assert study.choose({"clear": clear, "mixed": mixed, "slight": slight}, reference) == "clear"
    assert study.choose({"mixed": mixed, "slight": slight}, reference) == "slight"
    assert study.choose({"mixed": mixed}, reference) is None
    assert study.ship(clear, reference) == (True, "10.0 % below the reference, every domain better")
    ok, why = study.ship(slight, reference)
    assert not ok and why == "2.0 % below the reference, not 5 %"
    one_worse = _domains([8.0] * 3, [8.0] * 3, [8.0] * 3, [10.1] * 3)
    ok, why = study.ship(one_worse, reference)
    assert not ok and why.startswith("worse in mean on ") and why.endswith(study.SHIFTED[3])


def test_mvsnet_rule_wants_the_cost_bound_90_percent_of_the_larger_reference_gain_and_no_domain_clearly_worse():
    rule = benchmark_module("mvsnet_recipe")

    def s(gain, cost, noisy=None):
        """A (row, split, size)'s summary: mean rel falls by ``gain``; ``noisy``: that domain's (mean, lo, hi)."""
        domains = {d: (-gain, -gain - 0.1, -gain + 0.1) for d in DOMAINS}
        return {"change": (-gain, -gain - 0.2, -gain + 0.2), "time_ratio": cost,
                "domains": {**domains, **({"noisy": noisy} if noisy else {})}}

    sizes = ["96x128", "192x256"]
    rows = {"mvs-default": s(1.0, 5.0), "mvs-all": s(1.2, 6.0),  # the larger reference gain: 1.2, so 1.08 needed
            "mvs-decoder": s(1.1, 2.0),
            "mvs-decoder-2": s(1.15, 1.8, noisy=(0.1, -0.1, 0.3)),  # worse in mean, inside the spread: passes
            "mvs-tail": s(1.1, 1.5, noisy=(0.1, 0.05, 0.2)),  # clearly worse on one domain
            "mvs-1": s(1.0, 1.3),  # 83 % of the larger gain
            "mvs-half": s(1.2, 2.6)}  # above 2.5x
    summaries = {(r, "val3", z): v for r, v in rows.items() for z in sizes}
    summaries["mvs-decoder-half", "val3", "96x128"] = s(1.2, 1.2)  # not measured at the other size
    choice, lines = rule.choose(summaries, sizes)
    assert choice == "mvs-decoder-2"
    said = {line.split("`")[1]: line for line in lines}
    assert "passes" in said["mvs-decoder"] and "passes" in said["mvs-decoder-2"]
    assert "noisy worse beyond the spread" in said["mvs-tail"] and "83% of the larger reference gain" in said["mvs-1"]
    assert "2.60× plain" in said["mvs-half"] and "not measured" in said["mvs-decoder-half"]
    assert "6.00× plain" in said["mvs-all"]
    # a later round's bound of rule 1 (the fourth's: 3x plain): mvs-half passes at 2.6x, and is the cheapest left
    wider = {k: v for k, v in summaries.items() if k[0] in ("mvs-default", "mvs-all", "mvs-half", "mvs-tail")}
    assert rule.choose(wider, sizes, cost=3.0)[0] == "mvs-half" and rule.choose(wider, sizes)[0] is None
    # where neither reference gains, a candidate must not raise mean rel
    flat = {k: ({**v, "change": (0.0, -0.1, 0.1)} if k[0] in rule.REFERENCES else v) for k, v in summaries.items()}
    assert rule.choose(flat, sizes)[0] == "mvs-1"


def test_size_recipe_rule_wants_every_model_of_a_family_clear_at_every_size():
    rule = benchmark_module("size_recipe")

    def s(gain, cost, hi=None, noisy=None):
        """A cell's summary: mean rel falls by ``gain`` (ratio 1 - gain / 10), the interval's upper end ``hi``;
        ``noisy``: that domain's (mean, lo, hi)."""
        domains = {d: (-gain, -gain - 0.1, -gain + 0.1) for d in DOMAINS}
        return {"change": (-gain, -gain - 0.2, -gain + 0.2 if hi is None else hi), "time_ratio": cost,
                "ratio": 1 - gain / 10, "domains": {**domains, **({"noisy": noisy} if noisy else {})}}

    sizes, models = ["96x128", "576x768"], ["supervised", "meta", "mvsnet"]
    cells = {"default": s(1.0, 1.8), "train-size": s(1.5, 1.5), "bound-down": s(2.0, 1.9),
             "bound-up": s(2.5, 1.9), "steps-6": s(3.0, 2.4), "two-stages": s(1.2, 1.9)}
    summaries = {(m, r, "val3", z): v for m in models for r, v in cells.items() for z in sizes
                 if r in rule.rows_of(m)}
    summaries["meta", "bound-up", "val3", "576x768"] = s(2.5, 1.9, hi=0.05)  # one model's interval reaches zero
    summaries["supervised", "bound-down", "val3", "96x128"] = s(2.0, 1.9, noisy=(0.02, -0.1, 0.1))  # worse in mean
    for z in sizes:  # MVSNet: its default costs 5x; at most 1.1 times that
        summaries["mvsnet", "default", "val3", z] = s(1.0, 5.0)
        summaries["mvsnet", "steps-6", "val3", z] = s(3.0, 5.4)
        summaries["mvsnet", "bound-up", "val3", z] = s(2.5, 5.6)
    chosen = rule.choose(summaries, models, sizes)
    assert chosen["CasMVSNet"][0] == "train-size"  # bound-up, bound-down fail; steps-6 costs 2.4x; 1.5 > 1.2
    assert chosen["MVSNet"][0] == "steps-6" and "two-stages" not in rule.rows_of("mvsnet")
    said = {line.split("`")[1]: line for line in chosen["CasMVSNet"][1]}
    assert "meta at 576x768: interval of the change" in said["bound-up"]
    assert "supervised at 96x128: noisy worse in mean" in said["bound-down"]
    assert "2.40x plain (at most 2.00x)" in said["steps-6"] and "passes" in said["two-stages"]
    assert "5.60x plain (at most 5.50x)" in {line.split("`")[1]: line for line in chosen["MVSNet"][1]}["bound-up"]
    del summaries["meta", "train-size", "val3", "96x128"]  # a missing cell: not judged
    again = rule.choose(summaries, models, sizes)["CasMVSNet"]
    assert again[0] == "two-stages" and any("train-size" in x and "not measured" in x and "(not: meta at 96x128)"
                                            in x for x in again[1])


def test_size_bound_rule_pairs_bound_up_with_the_default_sample_by_sample():
    rule = benchmark_module("size_bound")

    def cells(drop, seconds, noisy_drop=None):
        """Cells of 6 scenes x 2 samples per domain: plain rel 10 + scene / 10 (1 s), adapted ``drop`` lower
        (``noisy_drop`` in ``noisy``), ``seconds`` per adapted call."""
        return {d: {"samples": [{"scene": f"{d}_{i}", "plain": {"rel": 10 + i / 10, "seconds": 1.0},
                                 "adapted": {"rel": 10 + i / 10 - (noisy_drop if d == "noisy" and noisy_drop
                                                                     is not None else drop),
                                             "seconds": seconds, "steps": 3, "rejected": 0}}
                                for i in range(SCENES) for _ in range(2)]} for d in DOMAINS}

    default = cells(1.0, 2.0)
    c = rule.against_default(cells(1.5, 2.1), default)
    assert c["change"] == pytest.approx((-0.5, -0.5, -0.5)) and c["cost"] == pytest.approx(1.05)
    assert all(v == pytest.approx((-0.5, -0.5, -0.5)) for v in c["domains"].values())
    sizes, models = ["192x256", "384x512"], ["supervised", "meta", "mvsnet"]
    good = {(m, z): c for m in models for z in sizes}
    assert rule.verdict(good, models, sizes) == {"CasMVSNet": [], "MVSNet": []}
    bad = dict(good)
    bad["meta", "384x512"] = rule.against_default(cells(1.5, 2.4, noisy_drop=0.9), default)  # 1.2x, noisy worse
    bad["mvsnet", "192x256"] = rule.against_default(cells(0.9, 2.0), default)  # worse in mean
    said = rule.verdict(bad, models, sizes)
    assert said["CasMVSNet"] == ["meta at 384x512: noisy +0.100 worse in mean than the default",
                                 "meta at 384x512: 1.20x the default's cost (at most 1.1x)"]
    assert said["MVSNet"][0] == "mvsnet at 192x256: mean change +0.100 against the default"
    spread = {d: {"samples": [{**s, "adapted": {**s["adapted"], "rel": s["adapted"]["rel"] + (-1.2 if i % 6 == 0
                                                                                              else 0.2)}}
                              for i, s in enumerate(v["samples"])]} for d, v in default.items()}
    wide = rule.against_default(spread, default)  # mean -0.033: below zero, but the interval reaches above it
    assert wide["change"][0] < 0 < wide["change"][2]
    assert rule.failures({("meta", "192x256"): wide}, ["meta"], ["192x256"]) == []  # the interval asked from 384
    assert "reaches zero" in rule.failures({("meta", "384x512"): wide}, ["meta"], ["384x512"])[0]
    del bad["supervised", "192x256"]
    assert rule.verdict(bad, models, sizes)["CasMVSNet"] is None


def test_size_anchor_rule_keeps_every_done_when_the_default_meets_and_wants_a_lower_mean_above_384():
    rule = benchmark_module("size_anchor")

    def s(hi=-0.1, cost=1.5, noisy=-0.2):
        """A cell's summary against plain: the change's interval up to ``hi``, ``noisy``'s mean, ``cost`` x plain."""
        return {"change": (-0.5, -0.9, hi), "time_ratio": cost,
                "domains": {**{d: (-0.5, -0.9, -0.1) for d in DOMAINS}, "noisy": (noisy, -0.5, 0.3)}}

    def paired(mean):
        return {"change": (mean, mean - 0.1, mean + 0.1)}

    sizes, models = ["96x128", "192x256", "384x512"], ["supervised"]
    summaries = {("supervised", r, "val5", z): s() for r in rule.ROWS for z in sizes}
    summaries["supervised", "default", "val5", "96x128"] = s(noisy=0.05)  # the default misses the done-when at 96
    comparisons = {("supervised", "96x128"): paired(0.1), ("supervised", "192x256"): paired(0.0),
                   ("supervised", "384x512"): paired(-0.2)}
    # at 96 the candidate meets it where the default does not, though worse in mean: passes
    assert rule.failures(summaries, comparisons, models, sizes) == []
    # at 192 (the same setting) nothing is judged, even where neither meets the done-when
    summaries["supervised", "default", "val5", "192x256"] = summaries["supervised", "bound-192", "val5",
                                                                       "192x256"] = s(hi=0.1)
    assert rule.failures(summaries, comparisons, models, sizes) == []
    worse = {**comparisons, ("supervised", "384x512"): paired(0.01)}
    assert rule.failures(summaries, worse, models, sizes) == ["supervised at 384x512: mean change +0.010 against "
                                                              "the default"]
    summaries["supervised", "bound-192", "val5", "384x512"] = s(cost=2.1)  # the default meets it there, this not
    said = rule.failures(summaries, comparisons, models, sizes)
    assert said == ["supervised at 384x512: the default meets the done-when, bound-192 not (2.10x plain (at most "
                    "2.00x))"]
    summaries["supervised", "bound-192", "val5", "96x128"] = s(noisy=0.01)  # neither meets it at 96, and worse
    assert "neither meets the done-when" in rule.failures(summaries, comparisons, models, sizes)[0]
    comparisons["supervised", "96x128"] = paired(-0.05)  # neither, but better in mean: allowed
    assert not any("96x128" in x for x in rule.failures(summaries, comparisons, models, sizes))
    assert rule.CANDIDATES["bound-192"][0](192) == {} and rule.CANDIDATES["bound-192"][0](384)["max_step"] == \
        pytest.approx(0.006 * 2 ** 0.5)
    del comparisons["supervised", "384x512"]
    assert rule.failures(summaries, comparisons, models, sizes) is None


def test_size_steps_rule_wants_the_done_when_a_lower_mean_and_a_clear_gain_at_the_largest_size():
    rule = benchmark_module("size_steps")

    def s(hi=-0.1, cost=1.5, noisy=-0.2):
        """A cell's summary against plain: the change's interval up to ``hi``, ``noisy``'s mean, ``cost`` x plain."""
        return {"change": (-0.5, -0.9, hi), "time_ratio": cost,
                "domains": {**{d: (-0.5, -0.9, -0.1) for d in DOMAINS}, "noisy": (noisy, -0.5, 0.3)}}

    def paired(mean, hi):
        return {"change": (mean, mean - 0.3, hi)}

    sizes, models = ["384x512", "576x768"], ["supervised", "meta"]
    summaries = {(m, r, "val5", z): s() for m in models for r in rule.CANDIDATES for z in sizes}
    comparisons = {(m, z): paired(-0.2, 0.05 if z == "384x512" else -0.01) for m in models for z in sizes}
    # the interval against the default is asked at the largest size only
    assert rule.failures(summaries, comparisons, models, sizes) == []
    comparisons["meta", "576x768"] = paired(-0.2, 0.0)
    assert rule.failures(summaries, comparisons, models, sizes) == [
        "meta at 576x768: interval of the change against the default -0.200 [-0.500, 0.000] reaches zero"]
    comparisons["meta", "576x768"] = paired(-0.2, -0.01)
    comparisons["supervised", "384x512"] = paired(0.0, 0.2)
    assert rule.failures(summaries, comparisons, models, sizes) == ["supervised at 384x512: mean change +0.000 "
                                                                    "against the default"]
    comparisons["supervised", "384x512"] = paired(-0.2, 0.05)
    summaries["meta", "steps-6", "val5", "384x512"] = s(cost=2.01, noisy=0.001)  # the done-when against plain
    assert rule.failures(summaries, comparisons, models, sizes) == [
        "meta at 384x512: noisy worse in mean", "meta at 384x512: 2.01x plain (at most 2.00x)"]
    # six steps from four times the training height, the default's bound at every size
    assert rule.CANDIDATES["steps-6"][0](192) == {} and rule.CANDIDATES["steps-6"][0](384) == {
        "max_step": pytest.approx(0.006 * 2 ** 0.5), "steps": 6}
    assert "steps" not in rule.CANDIDATES["steps-6"][0](383)
    del summaries["supervised", "default", "val5", "576x768"]
    assert rule.failures(summaries, comparisons, models, sizes) is None


def test_size_onednn_rule_wants_the_done_when_no_loss_beyond_the_spread_and_a_lower_cost():
    rule = benchmark_module("size_onednn")

    def s(hi=-0.1, cost=1.5, noisy=-0.2):
        """A cell's summary against plain: the change's interval up to ``hi``, ``noisy``'s mean, ``cost`` x plain."""
        return {"change": (-0.5, -0.9, hi), "time_ratio": cost,
                "domains": {**{d: (-0.5, -0.9, -0.1) for d in DOMAINS}, "noisy": (noisy, -0.5, 0.3)}}

    def paired(mean, cost=0.8):
        return {"change": (mean, mean - 0.1, mean + 0.1), "cost": cost}

    sizes, models = ["96x128", "384x512"], ["supervised", "mvsnet"]
    summaries = {(m, r, "val5", z): s(cost=1.5 if m == "supervised" else 5.0)
                 for m in models for r in ("default", rule.ROW) for z in sizes}
    comparisons = {(m, z): paired(0.05) for m in models for z in sizes}  # within the spread, cheaper: passes
    assert rule.failures(summaries, comparisons, models, sizes) == []
    comparisons["mvsnet", "384x512"] = paired(0.15)  # worse beyond the spread (the interval from +0.05)
    assert rule.failures(summaries, comparisons, models, sizes) == [
        "mvsnet at 384x512: worse than the default beyond the spread (interval from +0.050)"]
    comparisons["mvsnet", "384x512"] = paired(0.0, cost=1.0)  # not cheaper
    assert rule.failures(summaries, comparisons, models, sizes) == ["mvsnet at 384x512: 1.00x the default's cost"]
    comparisons["mvsnet", "384x512"] = paired(0.0)
    summaries["supervised", rule.ROW, "val5", "96x128"] = s(noisy=0.01)  # the default meets it there, this not
    assert rule.failures(summaries, comparisons, models, sizes) == [
        "supervised at 96x128: the default meets the done-when, onednn-forward not (noisy worse in mean)"]
    summaries["supervised", "default", "val5", "96x128"] = s(noisy=0.02)  # neither, and not better in mean
    assert "neither meets the done-when" in rule.failures(summaries, comparisons, models, sizes)[0]
    comparisons["supervised", "96x128"] = paired(-0.05)  # neither, but better in mean: allowed
    assert rule.failures(summaries, comparisons, models, sizes) == []
    fields = {m: rule.candidates(m)[rule.ROW][0](384) for m in models}  # the family's default with the runtime
    assert fields["supervised"]["max_step"] == pytest.approx(0.006 * 2 ** 0.5) and "max_step" not in fields["mvsnet"]
    assert all(f["runtime"].onednn_forward for f in fields.values())
    del comparisons["mvsnet", "96x128"]
    assert rule.failures(summaries, comparisons, models, sizes) is None


def test_onednn_cost_rule_wants_no_size_dearer_beyond_the_spread_and_each_model_cheaper_over_the_sizes():
    rule = benchmark_module("onednn_cost")
    g, low, high = rule.log_interval([2.0, 0.5])  # the geometric mean of 2 and 1/2 is 1
    assert g == pytest.approx(1.0) and low < 1 < high
    assert rule.log_interval([0.8, 0.8, 0.8]) == pytest.approx((0.8, 0.8, 0.8))

    def c(*ratios):
        """A cell whose samples took 1 s with the default and ``ratio`` s with onednn-forward."""
        return {"samples": [{"plain": {"seconds": 0.5}, "default": {"seconds": 1.0},
                             "onednn-forward": {"seconds": r}} for r in ratios]}

    models, sizes = ["supervised", "mvsnet"], ["96x128", "576x768"]
    cells = {(m, z): c(0.7, 0.8, 0.75) for m in models for z in sizes}
    assert rule.failures(cells, models, sizes) == []
    assert rule.to_plain(cells["mvsnet", "96x128"], "default") == pytest.approx(2.0)
    cells["mvsnet", "576x768"] = c(0.98, 1.03, 1.01)  # the same within the spread: allowed
    assert rule.failures(cells, models, sizes) == []
    cells["mvsnet", "576x768"] = c(1.02, 1.04, 1.03)  # dearer beyond the spread
    assert rule.failures(cells, models, sizes)[0].startswith("mvsnet at 576x768: dearer than the default")
    cells["mvsnet", "96x128"] = c(1.0, 1.01, 0.99)  # and then not cheaper over the sizes
    assert rule.failures(cells, models, sizes)[-1].startswith("mvsnet over the sizes: not cheaper")
    del cells["supervised", "96x128"]
    assert rule.failures(cells, models, sizes) is None
