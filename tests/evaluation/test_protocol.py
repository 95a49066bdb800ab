"""The results protocol: val/test splits of the stored scenes, the tuning choice, cells over training seeds."""

from __future__ import annotations

import argparse
import json

import pytest

from viola_rl.commands.eval import main as eval_main
from viola_rl.evaluation.protocol import Candidate, TuningGrid, choose, pooled_pairs, seed_cells
from viola_rl.evaluation.results import ResultsFile
from viola_rl.evaluation.splits import (
    SplitError,
    episodes_per_run,
    require_split,
    runs_for,
    runs_of,
    selection_episodes,
    split_of,
)


def ep(run: int, episode: int, success: bool, variant: str = "canonical", **kw) -> dict:
    return {"variant": variant, "run": run, "episode": episode, "success": success, **kw}


def test_splits_partition_the_three_runs():
    assert runs_of("val") == (0,) and runs_of("test") == (1, 2)
    assert [split_of(r) for r in (0, 1, 2)] == ["val", "test", "test"]
    with pytest.raises(ValueError, match="run 3 is in no split"):
        split_of(3)
    with pytest.raises(ValueError, match="unknown split 'train'"):
        runs_of("train")
    assert runs_for("test", None) == [1, 2] and runs_for(None, None) == [0] and runs_for("test", [2]) == [2]
    with pytest.raises(ValueError, match=r"runs \[0, 1\] are not all in split 'test'"):
        runs_for("test", [0, 1])


def test_a_total_of_episodes_is_shared_out_over_the_splits_runs():
    assert episodes_per_run(50, "test") == 25 and episodes_per_run(50, "val") == 50
    assert episodes_per_run(2, "test") == 1 and episodes_per_run(3, "test") == 2  # rounded up, never short
    with pytest.raises(ValueError, match="unknown split"):
        episodes_per_run(10, "train")


def test_choices_never_read_test_episodes_and_tables_never_read_val_ones():
    val, test = [ep(0, 0, True)], [ep(1, 0, True), ep(2, 3, False)]
    assert selection_episodes(val) == val
    with pytest.raises(SplitError, match="choices are made on val scenes"):
        selection_episodes(val + test)
    assert require_split(test, "test") == test
    with pytest.raises(SplitError, match="got a 'val' one"):
        require_split(test + val, "test")
    # an episode whose recorded split disagrees with its run was written under another definition
    with pytest.raises(SplitError, match="records split 'test' but run 0 is in 'val'"):
        require_split([ep(0, 0, True, split="test")], "val")


def test_the_choice_is_the_lowest_heldout_loss_over_the_whole_grid():
    grid = TuningGrid(lrs=(3e-4, 1e-3), steps=2000, snapshot_every=1000)
    assert grid.candidate_steps == [1000, 2000]
    losses = {(3e-4, 1000): -1.0, (3e-4, 2000): -3.0, (1e-3, 1000): -2.5, (1e-3, 2000): -2.9}
    cands = [Candidate(lr, s, v) for (lr, s), v in losses.items()]
    assert choose(cands, grid) == Candidate(3e-4, 2000, -3.0)
    with pytest.raises(ValueError, match=r"missing candidates .*\(0.001, 2000\)"):
        choose(cands[:3], grid)
    with pytest.raises(ValueError, match="multiple of snapshot_every"):
        TuningGrid(steps=1500, snapshot_every=1000)


def test_a_cell_is_mean_and_std_over_seeds_of_test_episodes():
    by_seed = {
        0: [ep(1, 0, True), ep(1, 1, True), ep(2, 0, False), ep(2, 1, True)],  # 75 %
        1: [ep(1, 0, False), ep(1, 1, True), ep(2, 0, False), ep(2, 1, True)],  # 50 %
        2: [ep(1, 0, True), ep(1, 1, True), ep(2, 0, True), ep(2, 1, True), ep(1, 0, False, "placement")],
    }
    cells = seed_cells(by_seed)
    c = cells["canonical"]
    assert c["seeds"] == {0: 0.75, 1: 0.5, 2: 1.0}
    assert c["mean"] == pytest.approx(0.75)
    assert c["std"] == pytest.approx(((0.0 + 0.0625 + 0.0625) / 3) ** 0.5)  # ddof = 0
    assert c["pooled"]["successes"] == 9 and c["pooled"]["episodes"] == 12
    assert cells["placement"]["seeds"] == {2: 0.0}
    with pytest.raises(SplitError):
        seed_cells({0: [ep(0, 0, True)]})


def test_paired_tests_pool_seed_run_episode_keys_both_methods_have():
    a = {0: [ep(1, e, True) for e in range(6)], 1: [ep(1, e, e < 3) for e in range(6)]}
    b = {0: [ep(1, e, False) for e in range(6)], 1: [ep(1, e, e == 5) for e in range(6)], 2: [ep(1, 0, True)]}
    (p,) = pooled_pairs({"viola": a, "bc": b}, "canonical", ("viola", "bc"))
    assert (p.a, p.b, p.pairs, p.seeds) == ("viola", "bc", 12, [0, 1])  # seed 2 of bc has no partner
    assert (p.only_a, p.only_b) == (9, 1)
    assert p.rate_a == pytest.approx(9 / 12) and p.rate_b == pytest.approx(1 / 12)
    assert p.p == pytest.approx(2 * 11 / 2**10)  # exact two-sided McNemar on 9 vs 1
    assert pooled_pairs({"viola": a}, "canonical", ("viola", "bc")) == []


def test_eval_cli_refuses_runs_outside_the_split(tmp_path):
    with pytest.raises(SystemExit, match="not all in split 'test'"):
        eval_main([str(tmp_path / "missing.pt"), "--split", "test", "--runs", "0,1"])


# ------------------------------------------------------------------------------------ benchmarks/task_table.py
def test_work_plan_puts_the_informative_cells_first_and_covers_every_cell_once(load_script):
    tt = load_script("benchmarks/task_table.py")
    plan = tt.work_plan({"viola": 3, "bc_rnn": 3, "bc": 2, "patch": 1})
    names = [str(i) for i in plan]
    assert names[:6] == [
        "tune viola", "eval viola seed 0 canonical", "eval viola seed 0 placement",
        "tune bc_rnn", "eval bc_rnn seed 0 canonical", "eval bc_rnn seed 0 placement",
    ]  # fmt: skip
    evals = [(i.method, i.seeds[0], i.variant) for i in plan if i.kind == "eval"]
    expected = {(m, s, v) for m, n in (("viola", 3), ("bc_rnn", 3), ("bc", 2), ("patch", 1))
                for s in range(n) for v in tt.VARIANTS}  # fmt: skip
    expected |= {(m, 0, v) for m in tt.ABLATION_METHODS for v in tt.VARIANTS}  # Table 2: one seed
    expected |= {(tt.RPN_METHOD, s, "canonical") for s in range(3)}  # the RPN retest: VIOLA's seeds
    assert len(evals) == len(set(evals)) and set(evals) == expected
    # a seed is evaluated only after the item that makes its model
    made: set[tuple[str, int]] = set()
    tuned: set[str] = set()
    for item in plan:
        assert tt.policy_of(item.method) in tuned or item.kind == "tune", item  # trains with a tuned setting
        if item.kind == "tune":
            made.add((item.method, 0))
            tuned.add(item.method)
        elif item.kind == "train":
            made.update((item.method, s) for s in item.seeds)
        else:
            assert (item.method, item.seeds[0]) in made, item
    # Canonical and Placement of every VIOLA and BC-RNN seed come before any Distractor cell
    first_distractor = names.index(next(n for n in names if "distractor" in n))
    for m in ("viola", "bc_rnn"):
        for s in range(3):
            for v in ("canonical", "placement"):
                assert names.index(f"eval {m} seed {s} {v}") < first_distractor


def _results(path, method: str, seed: int, outcomes: dict) -> None:
    rf = ResultsFile(path)
    rf.start({"task": "sorting", "method": method, "model_sha256": f"{method}{seed}" * 8})
    for (variant, run), successes in outcomes.items():
        for e, s in enumerate(successes):
            rf.add({"variant": variant, "run": run, "episode": e, "success": bool(s), "length": 3,
                    "model_sha256": f"{method}{seed}" * 8, "split": split_of(run)})  # fmt: skip


def test_the_table_reports_seeds_pairs_and_targets_and_says_what_is_missing(load_script, tmp_path):
    tt = load_script("benchmarks/task_table.py")
    args = argparse.Namespace(
        task="sorting", out=str(tmp_path / "out"), results_dir=str(tmp_path / "results"), lrs=[1e-3],
        steps=1000, snapshot_every=1000, seeds=2, baseline_seeds=1, dataset=str(tmp_path / "d.hdf5"),
        episodes=2, preset="cpu",
    )  # fmt: skip
    table = tt.Table(args)
    ev = tmp_path / "out/eval"
    _results(ev / "viola_seed0.jsonl", "VIOLA", 0, {("canonical", 1): [1, 1], ("canonical", 2): [1, 0]})
    _results(ev / "viola_seed1.jsonl", "VIOLA", 1, {("canonical", 1): [1, 1], ("canonical", 2): [1, 1]})
    _results(ev / "bc_rnn_seed0.jsonl", "BC-RNN", 0, {("canonical", 1): [0, 0], ("canonical", 2): [1, 0]})
    written = table.write(tt.work_plan(table.seeds))
    md = (tmp_path / "results/sorting_table.md").read_text()
    assert "**PARTIAL**" in md
    assert "| Canonical | - | 25.0 (1 seed) | - | 87.5 ± 12.5 (2 seeds) | 87.6 | 62.8 |" in md
    # VIOLA vs BC-RNN on the 4 keys of seed 0 both have: 3 vs 1 success, only VIOLA 2, only BC-RNN 0
    assert "| Canonical | VIOLA vs BC-RNN | 4 | 75 % | 25 % | +50 | 2 | 0 | 0.500 |" in md
    assert "VIOLA - BC-RNN = +50 points, p 0.500 over 4 pairs: target (>= 20, p < 0.05) NOT met" in md
    assert "VIOLA 87.5 % against the floor 80 %: met" in md
    data = json.loads((tmp_path / "results/sorting_table.json").read_text())
    assert data["cells"]["viola"]["canonical"]["seeds"] == {"0": 0.75, "1": 1.0}
    assert {p.name for p in written} >= {"sorting_table.md", "sorting_table.json", "sorting_table.png"}
    # Table 2: an ablation row beside VIOLA's seed 0, paired on the same scenes
    _results(ev / "viola-random_erasing_seed0.jsonl", "VIOLA -random_erasing", 0,
             {("canonical", 1): [0, 0], ("canonical", 2): [0, 0]})  # fmt: skip
    table.write(tt.work_plan(table.seeds))
    abl = (tmp_path / "results/sorting_ablations.md").read_text()
    assert "| VIOLA (seed 0) | 75.0 (4) |  | - |" in abl
    assert "| w/o random erasing | 0.0 (4) | 0.250 | - |" in abl  # only VIOLA solved 3: p = 2 / 2**3
    # a val episode in a reported cell stops the table instead of being counted
    _results(ev / "bc_seed0.jsonl", "BC", 0, {("canonical", 0): [1, 1]})
    with pytest.raises(SplitError):
        table.write(tt.work_plan(table.seeds))


def test_a_job_on_a_new_machine_resumes_from_the_committed_results(load_script, tmp_path):
    """The job's ``--out`` does not outlive a machine; ``results/`` is committed. A fresh ``--out`` must take
    the committed tuning choice (not re-tune) and the committed episodes (a finished cell is not re-run, and
    rebuilding the table keeps it), and only when they were made on the same grid and dataset."""
    tt = load_script("benchmarks/task_table.py")

    def args(out, lrs=(1e-3,), dataset="d.hdf5"):
        return argparse.Namespace(
            task="sorting", out=str(tmp_path / out), results_dir=str(tmp_path / "results"), lrs=list(lrs),
            steps=1000, snapshot_every=1000, seeds=1, baseline_seeds=1, dataset=str(tmp_path / dataset),
            episodes=2, preset="cpu",
        )  # fmt: skip

    first = tt.Table(args("machine1"))
    first.tuning_file("viola").parent.mkdir(parents=True)
    tt.atomic_write_json(first.tuning_file("viola"), {
        "method": "viola", "grid": first.grid.to_dict(), "chosen": {"lr": 1e-3, "step": 1000, "heldout_loss": -1.0},
        "candidates": [{"lr": 1e-3, "step": 1000, "heldout_loss": -1.0}], "commit": "x", "criterion": "c"})  # fmt: skip
    both = {("canonical", 1): [1, 0], ("canonical", 2): [1, 1]}
    _results(tmp_path / "machine1/eval/viola_seed0.jsonl", "VIOLA", 0, both)
    _results(tmp_path / "machine1/eval/viola-random_erasing_seed0.jsonl", "VIOLA -random_erasing", 0, both)
    plan = tt.work_plan(first.seeds)
    first.write(plan)
    canonical = next(i for i in plan if str(i) == "eval viola seed 0 canonical")
    ablation = next(i for i in plan if str(i) == "eval viola-random_erasing seed 0 canonical")

    second = tt.Table(args("machine2"))  # an empty --out, the same results/
    assert json.loads(second.tuning_file("viola").read_text())["chosen"]["lr"] == 1e-3
    assert second.item_done(plan[0]) and second.item_done(canonical) and second.item_done(ablation)
    assert not second.item_done(next(i for i in plan if str(i) == "eval viola seed 0 placement"))
    second.write(plan)
    data = json.loads((tmp_path / "results/sorting_table.json").read_text())
    assert data["cells"]["viola"]["canonical"]["seeds"] == {"0": 0.75}  # kept, not wiped by the rebuild
    assert len(data["other_episodes"]["viola-random_erasing_seed0"]) == 4

    other = tt.Table(args("machine3", lrs=(1e-3, 3e-4), dataset="other.hdf5"))  # another grid and dataset
    assert not other.tuning_file("viola").exists()
    assert not other.item_done(canonical)


def test_paired_eval_compares_within_the_split_it_is_told(load_script, tmp_path, monkeypatch):
    pe = load_script("benchmarks/paired_eval.py")
    _results(tmp_path / "a.jsonl", "A", 0, {("canonical", 0): [1, 1, 1, 0]})
    _results(tmp_path / "b.jsonl", "B", 0, {("canonical", 0): [0, 1, 0, 0]})
    files = [f"a={tmp_path / 'a.jsonl'}", f"b={tmp_path / 'b.jsonl'}"]
    monkeypatch.setattr("sys.argv", ["paired_eval", *files, "--split", "val", "--out", str(tmp_path / "val")])
    pe.main()
    report = json.loads((tmp_path / "val.json").read_text())
    assert report["split"] == "val" and report["pairs"][0]["only_a"] == 2
    monkeypatch.setattr("sys.argv", ["paired_eval", *files, "--split", "test", "--out", str(tmp_path / "t")])
    with pytest.raises(SystemExit, match="4 episodes outside the 'test' split"):
        pe.main()
