"""Paired statistics over shared scenes (viola_rl.evaluation.stats), on results files the evaluator's own
ResultsFile writes."""

from __future__ import annotations

import json
import math

import pytest

from viola_rl.evaluation.results import ResultsFile
from viola_rl.evaluation.stats import (
    mcnemar_exact,
    paired_comparison,
    pairwise_markdown,
    read_successes,
    wilson_interval,
)


def test_mcnemar_exact_is_the_two_sided_binomial_tail_of_the_discordant_scenes():
    assert mcnemar_exact(0, 6) == pytest.approx(2 / 64)  # all 6 one way: 2 * (1/2)^6
    assert mcnemar_exact(2, 12) == mcnemar_exact(12, 2) == pytest.approx(2 * (1 + 14 + 91) / 2**14)
    assert mcnemar_exact(5, 5) == 1.0 and mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(6, 4) > 0.5  # a 6-4 split says nothing
    with pytest.raises(ValueError, match=">= 0"):
        mcnemar_exact(-1, 2)


def test_wilson_interval_matches_the_closed_form_and_stays_in_the_unit_interval():
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and 0.1 < hi < 0.2  # no success: the interval still leaves room above 0
    assert wilson_interval(20, 20)[1] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(11, 10)


def test_paired_comparison_scores_only_shared_scenes_and_counts_discordant_ones():
    base = {(0, e): e < 5 for e in range(10)}  # solves scenes 0-4
    better = {(0, e): e < 8 for e in range(12)}  # 0-7, and two scenes the baseline never ran
    worse = {(0, e): e in (0, 9) for e in range(10)}
    out = paired_comparison({"bc": base, "awr": better, "x": worse}, baseline="bc")
    assert len(out["scenes"]) == 10  # scenes 10 and 11 are not in every file
    m = out["methods"]
    assert (m["bc"]["successes"], m["awr"]["successes"], m["x"]["successes"]) == (5, 8, 2)
    assert m["awr"]["gain_points"] == pytest.approx(30.0) and m["x"]["gain_points"] == pytest.approx(-30.0)
    assert m["awr"]["se"] == pytest.approx(math.sqrt(0.8 * 0.2 / 10))
    pair = {(p["a"], p["b"]): p for p in out["pairs"]}
    assert (pair["bc", "awr"]["only_a"], pair["bc", "awr"]["only_b"]) == (0, 3)
    assert (pair["bc", "x"]["only_a"], pair["bc", "x"]["only_b"]) == (4, 1)  # 1-4 vs 0 and 9
    assert pair["bc", "awr"]["mcnemar_p"] == pytest.approx(mcnemar_exact(0, 3))
    with pytest.raises(ValueError, match="no evaluated scene"):
        paired_comparison({"a": {(0, 0): True}, "b": {(0, 1): True}})
    with pytest.raises(ValueError, match="baseline"):
        paired_comparison({"a": base}, baseline="bc")


def test_read_successes_filters_variant_and_scenes_and_skips_a_torn_last_line(tmp_path):
    path = tmp_path / "eval.jsonl"
    f = ResultsFile(path)
    f.start({"model_sha256": "abc", "task": "sorting"})
    for variant in ("canonical", "placement"):
        for e in range(6):
            f.add({"variant": variant, "run": 0, "episode": e, "success": e % 2 == 0})
    with open(path, "a") as fh:
        fh.write('{"type": "episode", "variant": "canonical", "run": 0, "epi')  # killed mid-write
    before = path.read_bytes()
    got = read_successes(path, "canonical", range(2, 6))
    assert got == {(0, 2): True, (0, 3): False, (0, 4): True, (0, 5): False}
    assert len(read_successes(path, "placement")) == 6
    assert path.read_bytes() == before  # reading never rewrites the file of a running evaluation
    with pytest.raises(FileNotFoundError, match="no such results file"):
        read_successes(tmp_path / "missing.jsonl", "canonical")


def test_read_successes_of_a_committed_table_matches_the_file_it_keeps(tmp_path):
    """``table.json#eval_x.jsonl`` (the episodes a results table JSON keeps) reads like the results file."""
    path = tmp_path / "eval_viola.jsonl"
    f = ResultsFile(path)
    f.start({"model_sha256": "abc", "task": "sorting"})
    for e in range(5):
        f.add({"variant": "canonical", "run": 0, "episode": e, "success": e < 3})
    table = tmp_path / "table.json"
    table.write_text(json.dumps({"episodes": {"eval_viola.jsonl": ResultsFile(path).episodes}}))
    got = read_successes(f"{table}#eval_viola.jsonl", "canonical", range(1, 5))
    assert got == read_successes(path, "canonical", range(1, 5)) == {(0, 1): True, (0, 2): True,
                                                                     (0, 3): False, (0, 4): False}  # fmt: skip
    with pytest.raises(ValueError, match="keeps no episodes of 'eval_bc.jsonl'"):
        read_successes(f"{table}#eval_bc.jsonl", "canonical")


def _results(tmp_path, solved: dict[str, dict[str, range]], n: int) -> dict:
    """One results file per method: {method: {variant: scenes solved out of 0..n-1}}; {method: path}."""
    files = {}
    for method, by_variant in solved.items():
        f = ResultsFile(tmp_path / f"{method}.jsonl")
        f.start({"model_sha256": method, "task": "sorting"})
        for variant, wins in by_variant.items():
            for e in range(n):
                f.add({"variant": variant, "run": 0, "episode": e, "success": e in wins})
        files[method] = f.path
    return files


def test_pairwise_markdown_compares_every_pair_per_variant_and_says_whether_the_ranking_holds(tmp_path):
    solved = {  # method -> variant -> scenes solved out of 0..9
        "viola": {"canonical": range(8), "placement": range(2)},
        "bc_rnn": {"canonical": range(5), "placement": range(3)},
        "bc": {"canonical": range(2)},  # placement not evaluated yet
    }
    files = _results(tmp_path, solved, 10)
    text, comparisons = pairwise_markdown(files, ["canonical", "placement"], ("viola", "bc_rnn", "bc"))
    # placement: the two methods that have it are paired; the ranking's verdict waits for bc
    assert set(comparisons) == {"canonical", "placement"}
    assert set(comparisons["placement"]["methods"]) == {"viola", "bc_rnn"}
    assert "| canonical | viola vs bc_rnn | 80 % | 50 % | +30 | 3 | 0 |" in text
    assert "| placement | viola vs bc_rnn | 20 % | 30 % | -10 | 0 | 1 |" in text
    # 3 of 10 discordant scenes all one way is p = 0.25 per step: the order holds in the rates only
    assert (
        "canonical: viola > bc_rnn > bc holds in the rates, not significantly (p >= 0.05 for viola > bc_rnn, "
        "bc_rnn > bc) (viola 80 %, bc_rnn 50 %, bc 20 %; McNemar p: viola vs bc_rnn 0.250, bc_rnn vs bc 0.250;"
    ) in text
    assert "placement: viola > bc_rnn > bc not judged yet (waits for bc)" in text
    alone, comparisons = pairwise_markdown({"viola": files["viola"]}, ["canonical"], ("viola", "bc"))
    assert comparisons == {} and "canonical" not in alone  # one method: nothing to pair
    text, comparisons = pairwise_markdown(
        {k: v for k, v in files.items() if k != "bc"}, ["canonical", "placement"], ("viola", "bc_rnn")
    )
    assert set(comparisons) == {"canonical", "placement"}
    assert "placement: viola > bc_rnn does NOT hold (viola 20 %, bc_rnn 30 %" in text


def test_ranking_verdict_says_which_steps_are_significant(tmp_path):
    # 40 scenes: viola solves 30, bc_rnn 15 (a subset), bc 14 (a subset of bc_rnn's)
    files = _results(
        tmp_path,
        {
            "viola": {"canonical": range(30)},
            "bc_rnn": {"canonical": range(15)},
            "bc": {"canonical": range(14)},
        },
        40,
    )
    text, cmp = pairwise_markdown(files, ["canonical"], ("viola", "bc_rnn", "bc"))
    p = {(q["a"], q["b"]): q["mcnemar_p"] for q in cmp["canonical"]["pairs"]}
    assert p[("viola", "bc_rnn")] < 0.05 < p[("bc_rnn", "bc")] == 1.0  # 15/0 discordant vs 1/0
    assert "holds in the rates, not significantly (p >= 0.05 for bc_rnn > bc)" in text
    # without the weak step, every step of the order is significant
    files = _results(tmp_path, {"viola": {"canonical": range(30)}, "bc": {"canonical": range(14)}}, 40)
    text, _ = pairwise_markdown(files, ["canonical"], ("viola", "bc"))
    assert "canonical: viola > bc holds, every step significant (p < 0.05)" in text
    # a stricter level turns the same evidence into "not significantly"
    text, _ = pairwise_markdown(files, ["canonical"], ("viola", "bc"), alpha=1e-6)
    assert "holds in the rates, not significantly (p >= 1e-06 for viola > bc)" in text
    # a reversed step is reported as not holding, with its p value
    text, _ = pairwise_markdown(files, ["canonical"], ("bc", "viola"))
    assert "canonical: bc > viola does NOT hold (bc 35 %, viola 75 %; McNemar p: bc vs viola" in text
