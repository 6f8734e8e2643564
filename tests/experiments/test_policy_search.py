"""Tables 5.3-5.5 at quick scale: every unit runs, the summaries put the thesis' numbers beside ours."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

import pytest

from ignota.experiments import policy_search as ps
from ignota.experiments.registry import experiments


#: tiny runs (the quick scale of ``reproduce`` is the thesis' protocol with fewer runs: minutes)
TINY = ps.PolicySearchConfig.quick()
UNITS = {"table-5.3": ps._units_5_3, "table-5.4": ps._units_5_4, "table-5.5": ps._units_5_5}
SUMMARIES = {"table-5.3": ps._summarise_5_3, "table-5.4": ps._summarise_5_4, "table-5.5": ps._summarise_5_5}


@pytest.fixture(scope="module")
def quick_results():
    return {name: {u.key: u.fn(**u.kwargs) for u in units("quick", TINY)} for name, units in UNITS.items()}


def test_registered_and_keys_unique():
    exps = experiments()
    for name in ("table-5.3", "table-5.4", "table-5.5"):
        assert exps[name].chapter == "ch5"
        for scale in ("quick", "paper"):
            keys = [u.key for u in exps[name].units(scale)]
            assert len(keys) == len(set(keys))
    paper = exps["table-5.3"].units("paper")
    runs = [u for u in paper if u.fn is ps.annealing_run]
    assert len(runs) == sum(r[2] for r in ps.TABLE_5_3)
    assert {u.kwargs["config"]["proposals"] for u in runs} == {1000}
    gaps_units = [u for u in exps["table-5.5"].units("paper")]
    assert sorted({(u.kwargs["cloning"], u.kwargs["gaps"]) for u in gaps_units}) == [(0.0, 0.95), (0.1, 0.425), (0.1, 0.85)]


def test_quick_tables(quick_results, tmp_path):
    for name, results in quick_results.items():
        json.dumps(results)
        section = SUMMARIES[name]("quick", results, tmp_path, TINY)
        json.dumps(section.data)
        assert section.figures and all(p.exists() for p in section.figures)
        assert "Welch" in section.markdown
        for r in results.values():
            if "best_exact_value" in r:
                assert r["best_exact_value"] <= 1.0  # goal tasks: at most +1 in a step
                assert len(r["estimated_returns"]) == 4
    md = ps._summarise_5_3("quick", quick_results["table-5.3"], tmp_path, TINY).markdown
    assert "-57.41" in md and "-681.3" in md and "-917.8" in md  # thesis figures beside ours
    bounds = quick_results["table-5.3"]["bounds-tunnels"]
    assert bounds["oracle"] == pytest.approx(-33.0, abs=1.5)
    assert bounds["random_mean"] < -500
    md5 = ps._summarise_5_5("quick", quick_results["table-5.5"], tmp_path, TINY).markdown
    assert "GAPS and perturbation > GAPS" in md5


def test_quick_scale_is_the_thesis_protocol_with_fewer_runs():
    units = [u for u in experiments()["table-5.3"].units("quick") if u.fn is ps.annealing_run]
    assert {u.kwargs["world"] for u in units} == set(ps.QUICK_WORLDS)
    assert {u.kwargs["population"] for u in units} == {10}
    cfg = units[0].kwargs["config"]
    assert (cfg["proposals"], cfg["episodes"], cfg["cooling"]) == (1000, 10, 0.9)
    assert 2 <= len([u for u in units if u.kwargs["world"] == "m-maze"]) < 39


def test_every_row_has_a_verdict(quick_results, tmp_path):
    """Rows not run at this scale say so; claims are tested by Welch between the two arms."""
    for name, summarise in SUMMARIES.items():
        rows = summarise("quick", quick_results[name], tmp_path, TINY).summary_rows
        assert rows and all(r["verdict"] in ("agrees", "disagrees") or r["verdict"].startswith("not enough runs (")
                            for r in rows)
    rows = ps._summarise_5_3("quick", quick_results["table-5.3"], tmp_path, TINY).summary_rows
    tunnels = next(r for r in rows if r["quantity"] == "tunnels pop 10: mean best estimated return")
    assert tunnels["verdict"] == "not enough runs (0)" and tunnels["ours"] is None


def _fake_run(world, variant, r, best, others):
    return {"world": world, "population": 10, "seed": r, "best_estimated_return": best, "best_exact_value": best,
            "estimated_returns": [best] + others, "seconds": 1.0, "env_steps": 1}


def test_the_two_readings_of_the_columns(tmp_path):
    # Every run's best member finds the optimum -4 in both arms (per-run best: no difference),
    # but with cloning the rest of the population follows it (caption: population means -4.5
    # against -9): the claim "cloning helps" holds under the caption's reading only.
    results = {}
    for r in range(6):
        jitter = 0.1 * (r % 3)
        results[f"t54-load-unload-sharing-pop10-run{r}"] = _fake_run("load-unload", "sharing", r, -4.0,
                                                                     [-4.5 - jitter] * 9)
        results[f"t54-load-unload-no-sharing-pop10-run{r}"] = _fake_run("load-unload", "no-sharing", r, -3.9 - jitter,
                                                                        [-9.5 - jitter] * 9)
    cfg = ps.PolicySearchConfig.paper()
    section = ps._summarise_5_4("paper", results, tmp_path, cfg)
    claim = section.data["claim-load-unload-sharing-vs-no-sharing"]
    assert claim["holds_caption"] is True and claim["holds"] is False
    assert "| caption |" in section.markdown
    cap = section.data["load-unload-sharing"]["caption"]
    assert cap["per_run"]["mean"] == pytest.approx(np.mean([np.mean([-4.0] + [-4.5 - 0.1 * (r % 3)] * 9) for r in range(6)]))
    assert cap["pooled"]["n"] == 60 and cap["exact"]["n"] == 0  # these runs stored no per-member exact values
    assert section.data["load-unload-sharing"]["welch_p_vs_thesis_caption"] is not None
    verdict = {r["quantity"]: r["verdict"] for r in section.summary_rows}
    assert verdict["load-unload: sharing beats no-sharing (caption: population means)"] == "agrees"
    assert verdict["load-unload: sharing beats no-sharing"] != "agrees"


def test_new_config_fields_keep_stored_units_current(monkeypatch):
    units = ps._units_5_4("paper", ps.PolicySearchConfig.paper())
    assert "acceptance" not in units[0].kwargs["config"] and "gaps_update" not in units[0].kwargs["config"]
    printed = ps._units_5_4("paper", ps.PolicySearchConfig(acceptance="printed", gaps_update="batch"))
    assert printed[0].kwargs["config"]["acceptance"] == "printed"
    assert "gaps_update" not in printed[0].kwargs["config"]  # Table 5.4 has no GAPS proposals
    # Table 5.5's GAPS runs: the default (per episode) is written out, the old default left out
    gaps = ps._units_5_5("paper", ps.PolicySearchConfig.paper())
    assert gaps and all(u.kwargs["config"]["gaps_update"] == "episode" for u in gaps)
    batch = ps._units_5_5("paper", ps.PolicySearchConfig(gaps_update="batch"))
    assert all("gaps_update" not in u.kwargs["config"] for u in batch)
    # and a unit that leaves it out runs with the old default, not today's
    seen = {}

    def fake(pomdp, acfg, gen, progress):
        seen["gaps_update"] = acfg.gaps_update
        raise RuntimeError("stop")

    import ignota.policies.annealing as annealing
    monkeypatch.setattr(annealing, "population_annealing", fake)
    for kwargs, expected in ((batch[0].kwargs, "batch"), (gaps[0].kwargs, "episode")):
        with pytest.raises(RuntimeError, match="stop"):
            ps.annealing_run(**kwargs)
        assert seen["gaps_update"] == expected


def test_paper_tables_read_each_store_and_keep_the_tail(tmp_path):
    # Runs stored through the runner's store under two acceptance rules: each store is read with
    # its own config (a run stored under another rule's arguments is not current there), the
    # run counts are stated, Table 5.3's pop-10 rows reuse 5.4's sharing units, and what follows
    # the marker line of the written file survives a regeneration.
    from ignota.experiments.runner import ResultStore

    revisions = {n: getattr(e, "revision", 0) for n, e in experiments().items()}
    for label, overrides, runs in (("text", {}, 3), ("printed", {"acceptance": "printed"}, 2)):
        cfg = ps.PolicySearchConfig(**overrides)
        store = ResultStore(tmp_path / "stores" / label, "paper", revisions)
        for u in ps._units_5_4("paper", cfg):
            r = int(u.key.rsplit("run", 1)[1])
            if u.kwargs["world"] == "load-unload" and r < runs:
                variant = "no-sharing" if "-no-sharing-" in u.key else "sharing"
                store.save("table-5.4", u, _fake_run("load-unload", variant, r, -4.0 - 0.1 * r, [-5.0 - r] * 9), 1.0)
    # a unit stored under the wrong rule's arguments is not read as current
    wrong = ps._units_5_4("paper", ps.PolicySearchConfig(acceptance="metropolis"))[0]
    ResultStore(tmp_path / "stores" / "printed", "paper", revisions).save(
        "table-5.4", wrong, _fake_run("load-unload", "sharing", 9, 0.0, [0.0] * 9), 1.0)
    got = ps.stored_results(tmp_path / "stores" / "printed", ps.PolicySearchConfig(acceptance="printed"))
    assert len(got["table-5.4"]) == 2 * 2 - 1 and got["table-5.5"] == {}
    text = ps.paper_tables(tmp_path / "stores")
    assert "`text` 5.4 6 of 134, 5.5 0 of 74" in text and "`printed` 5.4 3 of 134" in text
    assert "| text | 5.4 | load-unload | Information sharing | 3 [30] |" in text
    assert "| printed | 5.4 | load-unload | No information sharing | 2 [35] |" in text
    assert "| load-unload | 10 [10] | 3 [30] |" in text  # Table 5.3 from 5.4's sharing units
    assert "| text | load-unload | Information sharing > No information sharing |" in text
    doc = tmp_path / "tables.md"
    doc.write_text("old\n" + ps.KEEP_MARKER + "\n## Kept section\n")
    ps.write_paper_tables(tmp_path / "stores", doc)
    written = doc.read_text()
    assert written.startswith("# Chapter 5 at the thesis' protocol") and "old\n" not in written
    assert written.endswith(ps.KEEP_MARKER + "\n## Kept section\n")


def test_run_paper_stores_runs_only_what_is_missing_interleaved(tmp_path, monkeypatch):
    calls = []

    def fake_run(world, population, cloning, jumping, gaps, seed, config):
        calls.append((config.get("acceptance", "text"), seed))
        return _fake_run(world, "x", len(calls), -4.0, [-5.0] * 9)

    monkeypatch.setattr(ps, "annealing_run", fake_run)
    jobs = ps._paper_jobs(("text", "printed"), ("table-5.4",), ("load-unload",))
    assert len(jobs) == 2 * (30 + 35)
    # run 0 of every store and arm first, then run 1: a run stopped early is balanced
    assert [(label, u.key.split("-pop")[0]) for label, _, u in jobs[:5]] == [
        ("text", "t54-load-unload-sharing"), ("text", "t54-load-unload-no-sharing"),
        ("printed", "t54-load-unload-sharing"), ("printed", "t54-load-unload-no-sharing"),
        ("text", "t54-load-unload-sharing")]
    assert jobs[4][2].key.endswith("-run1") and jobs[-1][2].key.endswith("-no-sharing-pop10-run34")
    log = []
    assert ps.run_paper_stores(tmp_path, ("text", "printed"), ("table-5.4",), ("load-unload",), log=log.append) == 130
    assert len(calls) == 130 and {rule for rule, _ in calls} == {"text", "printed"} and len(log) == 130
    # everything is stored: a second call runs nothing; a lost file is run again, alone
    assert ps.run_paper_stores(tmp_path, ("text", "printed"), ("table-5.4",), ("load-unload",)) == 0
    (tmp_path / "printed/results/paper/table-5.4/t54-load-unload-no-sharing-pop10-run7.json").unlink()
    assert ps.run_paper_stores(tmp_path, ("text", "printed"), ("table-5.4",), ("load-unload",)) == 1
    assert calls[-1][0] == "printed" and len(calls) == 131


def test_policy_search_module_command_line(tmp_path):
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "ignota.experiments.policy_search", "tables", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.startswith("# Chapter 5 at the thesis' protocol")
    bad = subprocess.run([sys.executable, "-m", "ignota.experiments.policy_search", "run", str(tmp_path),
                          "--store", "nope"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "invalid choice: 'nope'" in bad.stderr and "Traceback" not in bad.stderr


def _fake_53(world, pop, r, best, others):
    return {"world": world, "population": pop, "seed": r, "best_estimated_return": best, "best_exact_value": best - 1,
            "estimated_returns": [best] + others, "exact_values": [best - 1] * (1 + len(others)), "seconds": 3.0,
            "cpu_seconds": 1.0 + r, "env_steps": 1}


def _tiny_stores(root):
    """Table 5.3 units in root/store (Small Maze pop 10 and 40, three runs each) and Table 5.4's
    Load/Unload sharing units in root/text (three runs), through the runner's store."""
    from ignota.experiments.runner import ResultStore

    revisions = {n: getattr(e, "revision", 0) for n, e in experiments().items()}
    store = ResultStore(root / "store", "paper", revisions)
    for u in ps._units_5_3("paper"):
        w, pop = u.kwargs.get("world"), u.kwargs.get("population")
        r = int(u.key.rsplit("run", 1)[1]) if "-run" in u.key else None
        if w == "small-maze" and pop in (10, 40) and r < 3:
            best = (-30.0 if pop == 10 else -13.0) - 0.5 * r
            store.save("table-5.3", u, _fake_53(w, pop, r, best, [best - 2 - r] * (pop - 1)), 3.0)
    text = ResultStore(root / "text", "paper", revisions)
    for u in ps._units_5_4("paper"):
        r = int(u.key.rsplit("run", 1)[1])
        if u.key.startswith("t54-load-unload-sharing-") and r < 3:
            text.save("table-5.4", u, _fake_53("load-unload", 10, r, -4.0 - 0.1 * r, [-4.5] * 9), 1.0)


def test_table_5_3_in_full_from_its_store_and_the_reusable_5_4_units(tmp_path, monkeypatch):
    _tiny_stores(tmp_path)
    results, prov = ps.table_5_3_results(tmp_path)
    assert prov == {"store": 6, "reused": 3, "refused": []}
    assert results["t53-load-unload-sharing-pop10-run2"]["best_estimated_return"] == pytest.approx(-4.2)
    text = ps.paper_tables(tmp_path)
    t53 = text.split("## Table 5.3: every row")[1].split("## Store")[0]
    assert "3 of them are the text store's Table 5.4" in t53 and "`store` 5.3 6 of 273 (and 3 from `text`'s 5.4)" in text
    assert "| load-unload | 10 [10] | 3 [30] |" in t53 and "| small-maze | 40 [40] | 3 [3] |" in t53
    assert "| small-maze | pop 40 > pop 10 | 3 [3], 3 [30] |" in t53  # the population claim, both readings
    assert "| small-maze | 10 | 3 [30] | 2.0 | 1.0 | 3.0 | 3.0 |" in t53  # CPU per run
    claim = ps._summarise_5_3("paper", results, tmp_path, ps.PolicySearchConfig.paper()).data["claim-small-maze-pop40-vs-pop10"]
    assert claim["t_caption"] > 0 and claim["holds_caption"] and claim["t_estimated"] > 0 and claim["holds"]
    assert claim["t_within_sd"] > 0 and claim["t_thesis"] == pytest.approx(7.99, abs=0.01)
    # a 5.4 unit that is not the same call as its 5.3 twin is not reused
    real = ps._units_5_4

    def other_seeds(scale, config=None):
        return [ps.Unit(u.key, u.fn, {**u.kwargs, "seed": u.kwargs["seed"] + 1}) for u in real(scale, config)]

    monkeypatch.setattr(ps, "_units_5_4", other_seeds)
    results, prov = ps.table_5_3_results(tmp_path)
    assert prov["reused"] == 0 and len(prov["refused"]) == 3 and "t53-load-unload-sharing-pop10-run0" not in results


def test_verdicts_from_the_stores_keep_entries_of_more_runs(tmp_path):
    import json

    _tiny_stores(tmp_path)
    path = tmp_path / "paper_results.json"
    path.write_text(json.dumps({"results": {"table-5.3": {
        "small-maze pop 10: mean best estimated return": {"ours": -27.0, "verdict": "disagrees", "p": 0.002, "n": 9,
                                                          "source": "x", "command": "c"},
        "small-maze pop 40: mean best estimated return": {"ours": -1.0, "verdict": "agrees", "p": 0.5, "n": 2,
                                                          "source": "x", "command": "c40"}}}}, indent=1) + "\n")
    before = path.read_text()
    lines = ps.update_paper_results(tmp_path, path)
    assert path.read_text() == before  # not written without write=True
    ps.update_paper_results(tmp_path, path, write=True)
    got = json.loads(path.read_text())["results"]
    assert got["table-5.3"]["small-maze pop 10: mean best estimated return"]["n"] == 9  # 9 recorded runs > 3 stored
    pop40 = got["table-5.3"]["small-maze pop 40: mean best estimated return"]
    assert pop40["n"] == 3 and pop40["ours"] == -13.5 and pop40["command"] == "c40"
    claim = got["table-5.3"]["small-maze: pop 40 beats pop 10 (caption: population means)"]
    assert claim["ours"].startswith("t = ") and claim["n"] == 3 and claim["command"] == "ignota reproduce table-5.3 --scale paper"
    assert got["table-5.4"]["load-unload sharing: mean best estimated return"]["n"] == 3
    assert any("small-maze pop 40" in line and "was -1.0" in line for line in lines)


def test_regeneration_drops_the_hand_written_table_5_3_section(tmp_path):
    doc = tmp_path / "tables.md"
    doc.write_text("old\n" + ps.KEEP_MARKER + "\n\n## Table 5.3: Small Maze and Tunnels rows\n\nold rows\n\n"
                   "<!-- end of: Table 5.3: Small Maze and Tunnels rows -->\n\n## Earlier runs\n\nkept\n")
    ps.write_paper_tables(tmp_path, doc)
    written = doc.read_text()
    assert "old rows" not in written and written.endswith(ps.KEEP_MARKER + "\n\n## Earlier runs\n\nkept\n")


def test_verdicts_command_line(tmp_path):
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "ignota.experiments.policy_search", "verdicts", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout == ""
    bad = subprocess.run([sys.executable, "-m", "ignota.experiments.policy_search", "verdicts", str(tmp_path),
                          "--file", str(tmp_path / "nope.json")], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "no such file" in bad.stderr and "Traceback" not in bad.stderr


def test_shipped_tables_are_the_shipped_stores(tmp_path):
    # docs/chapter5_paper_tables.md is what `tables` makes of docs/chapter5_paper/stores.tar.gz under
    # today's defaults (each store's config, the switch of gaps_update included): a changed default
    # that makes stored units stale, or a table edited by hand, fails here.
    import tarfile

    root = Path(__file__).resolve().parents[2] / "docs"
    with tarfile.open(root / "chapter5_paper" / "stores.tar.gz") as archive:
        archive.extractall(tmp_path, filter="data")
    text = ps.paper_tables(tmp_path)
    assert (root / "chapter5_paper_tables.md").read_text(encoding="utf-8").startswith(text.rstrip("\n"))
    for label, overrides, tables in ps.PAPER_STORES:
        cfg = replace(ps.PolicySearchConfig.paper(), **overrides)
        got = ps.stored_results(tmp_path / label, cfg, tables)
        for table, results in got.items():
            if table != "table-5.3":  # Table 5.3 reuses 69 of text's 5.4 units
                assert len(results) == len(ps._UNITS[table]("paper", cfg)), (label, table)
