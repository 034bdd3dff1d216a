"""The comparison's figures, markdown and plots, and the targets that benchmarks/policy_compare.py judges
on them, on a synthetic results dict (no training)."""

from __future__ import annotations

import numpy as np
import pytest

from catok.policy.report import comparison, format_results, write_results

TASKS = ["reach-v3", "push-v3"]


def _final(success: float, total_ms: float) -> dict:
    return {
        "success": {
            "mean": success,
            "ci95": [success - 0.1, success + 0.1],
            "per_task": dict.fromkeys(TASKS, success),
        },
        "robustness": {"undecodable": 0, "chunks": 10},
        "latency_ms": {"generate": total_ms - 1, "decode": 1.0, "total": total_ms, "tokens_per_chunk": 8.0},
    }


def _tok(name: str, curve: list[tuple[int, float]], final: float, total_ms: float) -> dict:
    return {
        "name": name,
        "tokens_per_chunk_train": 8.0,
        "train_seconds": 1.0,
        "final_loss": 0.5,
        "curve": [{"step": s, "success": v} for s, v in curve],
        "final": _final(final, total_ms),
    }


def results() -> dict:
    inter = {
        k: {"generate": v - 1, "decode": 1.0, "total": v, "tokens_per_chunk": 8.0}
        for k, v in {"catok": 10.0, "fast": 20.0, "oat": 12.0, "catok@4": 5.0}.items()
    }
    return {
        "setup": {
            "data": "d",
            "tasks": TASKS,
            "backbone": "llama-test",
            "horizon": 20,
            "n_execute": 10,
            "train": {"steps": 100, "batch_size": 8, "lr": 1e-3, "seed": 0},
            "eval_steps": [50, 100],
            "episodes_per_task_curve": 2,
            "episodes_per_task_final": 4,
            "notes": ["a note"],
        },
        "tokenizers": {
            "catok": _tok("catok", [(50, 0.7), (100, 0.8)], 0.8, 10.0),
            "fast": _tok("fast", [(50, 0.2), (100, 0.3)], 0.3, 20.0),
            "oat": _tok("oat", [(50, 0.5), (100, 0.6)], 0.6, 12.0),
        },
        "latency_interleaved": inter,
        "variants": {
            "catok@4: catok generating only its first 4 of 8 tokens (same policy)": {
                "success": {"mean": 0.5, "ci95": [0.4, 0.6], "per_task": dict.fromkeys(TASKS, 0.5)},
                "robustness": {"undecodable": 0, "chunks": 10},
                "latency_key": "catok@4",
                "label": "catok@4",
                "anytime": True,
            }
        },
    }


def _met(targets: list[dict]) -> list[bool | None]:
    return [t["met"] for t in targets]


def test_figures_and_targets_met_and_missed(benchmark_script):
    check_targets = benchmark_script("policy_compare").check_targets
    r = results()
    c = comparison(r["tokenizers"], 100, r["latency_interleaved"])
    assert c["catok_vs_best_baseline"] == {"catok": 0.8, "best_baseline": "oat", "best_baseline_success": 0.6}
    assert c["catok_steps_to_best_baseline"]["step"] == 50
    lat = c["latency_vs_fast"]
    assert lat["fast_over_catok"] == 2.0 and lat["prefix_variants_fast_over"] == {"catok@4": 4.0}
    assert not any("met" in v for v in c.values() if isinstance(v, dict))  # figures only, no verdicts
    assert _met(check_targets(c)) == [True, True, True]
    r["tokenizers"]["oat"]["final"]["success"]["mean"] = 0.9  # a better baseline, never reached by CATok
    r["latency_interleaved"]["catok"]["total"] = 15.0  # FAST / CATok = 1.33 < 1.7
    c = comparison(r["tokenizers"], 100, r["latency_interleaved"])
    assert c["catok_steps_to_best_baseline"]["step"] is None
    assert _met(check_targets(c)) == [False, False, False]


def test_markdown_and_figures(tmp_path, benchmark_script):
    r = results()
    r["comparison"] = comparison(r["tokenizers"], 100, r["latency_interleaved"])
    r["targets"] = benchmark_script("policy_compare").check_targets(r["comparison"])
    md = format_results(r)
    assert "| catok@4 | 8.0 |" in md and "FAST / catok@4 = 4.00x total" in md and "a note" in md
    assert "- End-to-end latency >= 1.7x lower than FAST: **met** (FAST / CATok = 2.00x total" in md
    assert "Machine:" not in md  # results written before machine info was recorded still render
    machine = {"platform": "p", "cpu_count": 2, "torch_threads": 1, "torch": "t", "python": "3"}
    r["setup"].update(machine=machine, loadavg_start=[0.5, 0, 0], loadavg_end=[1.25, 0, 0])
    r["latency_conditions"] = {"loadavg_start": [1.0, 0, 0], "loadavg_end": [1.0, 0, 0], "chunks": 30,
                               "torch_threads": 1, "time": "2026-01-01 00:00:00"}
    md = format_results(r)
    assert "Machine: p, 2 CPUs, 1 torch threads" in md
    assert "load average 0.50 at the start, 1.25 at the end" in md
    assert "30 chunks, load average 1.00 -> 1.00" in md
    write_results(r, tmp_path)
    for name in (
        "results.json",
        "results.md",
        "training_efficiency.png",
        "latency_vs_success.png",
        "success_per_task.png",
    ):
        assert (tmp_path / name).stat().st_size > 0, name


def test_targets_with_two_catok_tokenizers(benchmark_script):
    """K=16 and K=8 side by side: the more successful one is judged, against the baselines only."""
    check_targets = benchmark_script("policy_compare").check_targets
    r = results()
    r["tokenizers"]["catok16"] = _tok("catok", [(50, 0.9), (100, 0.95)], 0.95, 30.0)
    r["latency_interleaved"]["catok16"] = {
        "generate": 29.0, "decode": 1.0, "total": 30.0, "tokens_per_chunk": 16.0
    }
    c = comparison(r["tokenizers"], 100, r["latency_interleaved"])
    assert c["catok_judged"] == "catok16"
    best = {"catok": 0.95, "best_baseline": "oat", "best_baseline_success": 0.6}
    assert c["catok_vs_best_baseline"] == best
    assert c["latency_vs_fast"]["fast_over_catok"] == 20.0 / 30.0
    assert _met(check_targets(c)) == [True, True, False]
    # a curve that reaches the best baseline only after half of the steps misses the efficiency target
    r["tokenizers"]["catok16"]["curve"] = [{"step": 50, "success": 0.5}, {"step": 100, "success": 0.95}]
    c = comparison(r["tokenizers"], 100, r["latency_interleaved"])
    assert c["catok_steps_to_best_baseline"]["step"] == 100
    assert _met(check_targets(c)) == [True, False, False]


def test_eval_fractions_outside_the_run_are_refused(tmp_path):
    import pytest

    from catok.policy.compare import run_compare

    with pytest.raises(ValueError, match=r"eval_fractions must lie in \(0, 1\].*\[1\.5\]"):
        run_compare({"bin": "bin"}, "metaworld-mt10", tmp_path, eval_fractions=(0.5, 1.5))


def test_a_catok_folder_with_encode_time_search(tmp_path):
    from catok import get_preset
    from catok.model import CATokModel
    from catok.normalize import QuantileNormalizer
    from catok.policy.compare import get_tokenizer
    from catok.tokenizer import CATokTokenizer

    cfg = get_preset("tiny").model
    norm = QuantileNormalizer(np.full(4, -1.0, np.float32), np.ones(4, np.float32))
    CATokTokenizer(cfg, norm, CATokModel(cfg)).save_pretrained(tmp_path / "tok")
    tok, info = get_tokenizer(f"{tmp_path / 'tok'}@search3", 20, 4, np.zeros((1, 20, 4)), tmp_path, 1.0, 0)
    assert isinstance(tok, CATokTokenizer) and tok.encode_search == 3 and info["encode_search"] == 3
    plain, _ = get_tokenizer(str(tmp_path / "tok"), 20, 4, np.zeros((1, 20, 4)), tmp_path, 1.0, 0)
    assert plain.encode_search == 0
    with pytest.raises(ValueError, match="expected FOLDER@searchM with M >= 2 or FOLDER@prefixK, got @search1"):
        get_tokenizer(f"{tmp_path / 'tok'}@search1", 20, 4, np.zeros((1, 20, 4)), tmp_path, 1.0, 0)
    view, info = get_tokenizer(f"{tmp_path / 'tok'}@prefix3", 20, 4, np.zeros((1, 20, 4)), tmp_path, 1.0, 0)
    assert view.num_tokens == 3 and info["prefix_tokens"] == 3
    with pytest.raises(ValueError, match="expected FOLDER@prefixK with K >= 1, got @prefix0"):
        get_tokenizer(f"{tmp_path / 'tok'}@prefix0", 20, 4, np.zeros((1, 20, 4)), tmp_path, 1.0, 0)


def test_ablations_are_not_baselines_and_no_baseline_gives_no_verdict(benchmark_script):
    check_targets = benchmark_script("policy_compare").check_targets
    r = results()
    r["tokenizers"] = {
        "catok8": _tok("catok", [(50, 0.5), (100, 0.6)], 0.6, 10.0),
        "catok8c": _tok("catok-c", [(50, 0.5), (100, 0.64)], 0.64, 10.0),
    }
    c = comparison(r["tokenizers"], 100, {})
    assert c["catok_vs_best_baseline"] == {"catok": 0.6, "best_baseline": None, "best_baseline_success": None}
    assert "catok_steps_to_best_baseline" not in c
    assert _met(check_targets(c)) == [None]
    r["comparison"] = c
    assert "no baseline (BIN, FAST, OAT) in this run (catok8 0.600)" in format_results(r)
    r["tokenizers"]["oat"] = _tok("oat", [(50, 0.5), (100, 0.62)], 0.62, 10.0)
    c = comparison(r["tokenizers"], 100, {})
    best = {"catok": 0.6, "best_baseline": "oat", "best_baseline_success": 0.62}
    assert c["catok_vs_best_baseline"] == best
    assert _met(check_targets(c)) == [False, False]


def test_a_learned_baseline_fitted_for_a_step_budget(tmp_path):
    """``steps`` replaces the wall-clock budget, so that runs under different load fit alike."""
    import pytest

    from catok.policy.compare import get_tokenizer

    chunks = np.random.default_rng(0).uniform(-1, 1, (64, 20, 4)).astype(np.float32)
    _, info = get_tokenizer("oat", 20, 4, chunks, tmp_path / "oat", 1e6, 0, steps=3)
    assert info["steps"] == 3 and info["source"] == "fitted here (3 steps)"
    with pytest.raises(ValueError, match=r"'oat': steps must be a positive integer, got 0"):
        get_tokenizer("oat", 20, 4, chunks, tmp_path / "oat0", 1e6, 0, steps=0)


def test_a_bad_step_budget_is_refused_before_any_training(tmp_path):
    import pytest

    from catok.policy.compare import run_compare

    with pytest.raises(ValueError, match=r"tokenizer_steps: steps must be a positive integer, got -5"):
        run_compare({"bin": "bin", "oat": "oat"}, "metaworld-mt10", tmp_path, tokenizer_steps=-5)
    assert not (tmp_path / "tokenizers").exists()


def test_evaluated_tasks_default_to_the_datas_tasks():
    """Data of other Meta-World tasks are evaluated on those tasks, not on MT10."""
    from types import SimpleNamespace

    from catok.data.metaworld import resolve_tasks
    from catok.policy.compare import evaluated_tasks

    hard = SimpleNamespace(task_names=np.array(["stick-pull-v3", "assembly-v3", "stick-pull-v3"]))
    assert evaluated_tasks(hard) == ["stick-pull-v3", "assembly-v3"]
    assert evaluated_tasks(hard, "reach") == ["reach-v3"]
    assert evaluated_tasks(SimpleNamespace(task_names=None)) == resolve_tasks("mt10")


def test_tasks_the_data_lack_are_warned_about(caplog):
    from types import SimpleNamespace

    from catok.policy.compare import evaluated_tasks

    hard = SimpleNamespace(task_names=np.array(["stick-pull-v3"]))
    with caplog.at_level("WARNING", logger="catok.policy.compare"):
        assert evaluated_tasks(hard, "reach,stick-pull") == ["reach-v3", "stick-pull-v3"]
    assert "['reach-v3'] have no episodes in the training data" in caplog.text


def test_the_cli_flags_bind_to_the_functions_they_call(monkeypatch, tmp_path):
    """``catok policy eval|compare`` pass their flags on by name: each must be a keyword of the callee."""
    import argparse
    import inspect

    from catok.policy import cli, compare, rollout

    real, seen = inspect.signature(compare.run_compare), {}

    def fake_run_compare(*args, **kwargs):
        real.bind(*args, **kwargs)  # raises TypeError on a keyword run_compare does not take
        seen.update(kwargs)
        return {}

    monkeypatch.setattr(compare, "run_compare", fake_run_compare)
    p = argparse.ArgumentParser()
    cli.add_policy_parser(p.add_subparsers())
    argv = ["policy", "compare", "--out", str(tmp_path), "--episodes", "2", "--tokenizer-steps", "7"]
    assert cli.cmd_policy_compare(p.parse_args(argv)) == 0
    assert seen["episodes"] == 2 and seen["tokenizer_steps"] == 7 and seen["backbone"] == "llama-tiny"
    args = p.parse_args(["policy", "eval", "--policy", "x", "--prefix-tokens", "3"])
    names = ("seed", "max_steps", "n_execute", "num_steps", "decode_mode", "latency_chunks", "prefix_tokens")
    options = cli._options(args, *names)
    assert options["prefix_tokens"] == 3
    inspect.signature(rollout.evaluate_policy).bind("policy", args.tasks, args.episodes, **options)
