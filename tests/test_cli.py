import json

import numpy as np
import pytest

from catok.cli import main


def test_train_then_eval_end_to_end(tmp_path, capsys):
    out = tmp_path / "tok"
    assert (
        main(
            [
                "train",
                "--data",
                "metaworld-mt10",
                "--preset",
                "tiny",
                "--out",
                str(out),
                "--steps",
                "30",
                "--no-progress",
                "--threads",
                "1",
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "VRR" in printed and "held-out episodes" in printed
    assert {"config.json", "model.safetensors", "normalizer.json", "split.json", "eval.json"} <= {
        p.name for p in out.iterdir()
    }
    report_path = tmp_path / "eval.json"
    assert (
        main(
            [
                "eval",
                "--tokenizer",
                str(out),
                "--data",
                "metaworld-mt10",
                "--json",
                str(report_path),
                "--max-chunks",
                "128",
                "--no-speed",
            ]
        )
        == 0
    )
    report = json.loads(report_path.read_text())
    assert report["num_chunks"] == 128 and report["cr"] == pytest.approx(20 * 4 / 8)
    assert set(report["vrr"]) == {"0.005", "0.01", "0.02", "0.05"}
    assert 0 <= report["steps1"]["mse"] < 1.0 and report["codebook"]["codes_used"] >= 1
    held_out = json.loads((out / "split.json").read_text())["val"]
    assert report["split"]["val"] == held_out  # the episodes it was scored on, recorded
    assert json.loads((out / "eval.json").read_text())["split"]["val"] == held_out
    # the same chunks with encode-time search: recorded, and never worse
    searched_path = tmp_path / "eval_search.json"
    argv = ["eval", "--tokenizer", str(out), "--data", "metaworld-mt10", "--max-chunks", "128", "--no-speed"]
    assert main([*argv, "--search", "2", "--json", str(searched_path)]) == 0
    assert "search over 2 candidate codes per token" in capsys.readouterr().out
    searched = json.loads(searched_path.read_text())
    assert searched["encode_search"] == {"candidates": 2, "sweeps": 1} and report["encode_search"] is None
    assert searched["steps1"]["mse"] <= report["steps1"]["mse"] * (1 + 1e-6)
    assert main([*argv, "--search", "1"]) == 2
    assert "search must be 0 (off) or an int >= 2 (candidates per token), got 1" in capsys.readouterr().err
    # resume continues the same run for more steps
    assert (
        main(
            [
                "train",
                "--data",
                "metaworld-mt10",
                "--preset",
                "tiny",
                "--out",
                str(out),
                "--steps",
                "40",
                "--resume",
                "--no-progress",
                "--no-eval",
            ]
        )
        == 0
    )
    steps = [json.loads(line)["step"] for line in (out / "log.jsonl").read_text().splitlines()]
    assert steps[-1] == 40


def test_eval_reports_throughput(tiny_trained, tmp_path):
    path = tmp_path / "e.json"
    assert (
        main(
            [
                "eval",
                "--tokenizer",
                str(tiny_trained.out_dir),
                "--data",
                "metaworld-mt10",
                "--max-chunks",
                "64",
                "--json",
                str(path),
            ]
        )
        == 0
    )
    tp = json.loads(path.read_text())["throughput"]
    for key in (
        "encode_batch1",
        "encode_batch256",
        "decode_batch1_steps1",
        "decode_batch256_steps1",
        "decode_batch256_steps10",
        "threads",
    ):
        assert tp[key] > 0


@pytest.mark.parametrize(
    "argv,match",
    [
        (["train", "--data", "metaworld-mt10", "--preset", "smal", "--out", "x"], "Did you mean 'small'"),
        (["train", "--data", "no/such/file.npz", "--preset", "tiny", "--out", "x"], "neither a bundled"),
        (["train", "--data", "metaworld-mt1", "--preset", "tiny", "--out", "x"], "metaworld-mt10"),
        (["eval", "--tokenizer", "no/such/dir", "--data", "metaworld-mt10"], "does not exist"),
    ],
)
def test_user_errors_exit_2(argv, match, capsys):
    assert main(argv) == 2
    assert match in capsys.readouterr().err


@pytest.mark.parametrize(
    "error",
    [KeyError("val"), TypeError("f() got an unexpected keyword"), AttributeError("no attribute 'x'"),
     ImportError("cannot import name 'x' from 'catok.train'")],
)
def test_programming_errors_keep_their_traceback(monkeypatch, error):
    import catok.cli as cli

    def broken(args):
        raise error

    monkeypatch.setattr(cli, "cmd_presets", broken)
    with pytest.raises(type(error)):
        cli.main(["presets"])


def test_missing_optional_package_is_a_user_error(monkeypatch, capsys):
    import catok.cli as cli

    def needs_extra(args):
        try:
            import no_such_package_for_catok  # noqa: F401
        except ImportError as e:
            raise ImportError("this needs no_such_package_for_catok: pip install 'catok[extra]'") from e

    monkeypatch.setattr(cli, "cmd_presets", needs_extra)
    assert cli.main(["presets"]) == 2
    assert "pip install 'catok[extra]'" in capsys.readouterr().err


def test_bad_dataset_files(tmp_path, capsys):
    trunc = tmp_path / "t.npz"
    np.savez(trunc, actions=np.zeros((10, 4), np.float32), episode_ends=np.array([10]))
    trunc.write_bytes(trunc.read_bytes()[:50])
    assert main(["data", "info", str(trunc)]) == 2
    assert "t.npz" in capsys.readouterr().err
    ragged = tmp_path / "r.npz"
    np.savez(ragged, actions=np.zeros((10, 4), np.float32), episode_ends=np.array([4, 12]))
    assert main(["train", "--data", str(ragged), "--preset", "tiny", "--out", str(tmp_path / "o")]) == 2
    assert "ragged" in capsys.readouterr().err
    nan = tmp_path / "n.npz"
    a = np.zeros((10, 4), np.float32)
    a[6, 1] = np.nan
    np.savez(nan, actions=a, episode_ends=np.array([5, 10]))
    assert main(["train", "--data", str(nan), "--preset", "tiny", "--out", str(tmp_path / "o")]) == 2
    assert "episode 1 at step 1" in capsys.readouterr().err
    nokey = tmp_path / "k.npz"
    np.savez(nokey, action=a, ends=np.array([10]))
    assert main(["data", "info", str(nokey)]) == 2
    err = capsys.readouterr().err
    assert "missing key" in err and "'action'" in err


def test_data_info(capsys):
    assert main(["data", "info", "metaworld-mt10"]) == 0
    out = capsys.readouterr().out
    assert "200 episodes" in out and "action dim 4" in out


def test_presets_listed(capsys):
    assert main(["presets"]) == 0
    out = capsys.readouterr().out
    for name in ("libero", "bridge", "robotwin", "small", "small-rvq", "small-lin", "k8", "tiny"):
        assert name in out


@pytest.mark.parametrize(
    "variant,annealing,objective,mask",
    [("b", False, "flow", 0.0), ("D", False, "direct", 0.0), ("c", False, "direct", 0.5)],
)
def test_train_ablation_writes_the_variant(tmp_path, variant, annealing, objective, mask):
    from catok import CATokTokenizer

    out = tmp_path / variant
    argv = ["train", "--data", "metaworld-mt10", "--preset", "tiny", "--out", str(out), "--steps", "4",
            "--no-progress", "--no-eval", "--threads", "1", "--ablation", variant]
    assert main(argv) == 0
    dec = CATokTokenizer.from_pretrained(out).config.decoder
    got = (dec.conditional_annealing, dec.objective, dec.random_token_mask_prob)
    assert got == (annealing, objective, mask)
    assert CATokTokenizer.from_pretrained(out).name == f"catok-{variant.lower()}"


def test_train_ablation_rejects_unknown_variant(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--data", "metaworld-mt10", "--preset", "tiny", "--out", "x", "--ablation", "e"])
    assert "invalid choice: 'e'" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("flag", "read", "bad", "message"),
    [
        ("--tail-dropout", lambda c: c.decoder.tail_dropout_prob, "1.5",
         "tail_dropout_prob must be in [0, 1], got 1.5"),
        ("--zero-start", lambda c: c.loss.zero_start_fraction, "1.0",
         "zero_start_fraction must be in [0, 1), got 1.0"),
    ],
)
def test_train_option_is_recorded_and_checked(flag, read, bad, message, tmp_path, capsys):
    from catok import CATokTokenizer

    out = tmp_path / "ok"
    base = ["train", "--data", "metaworld-mt10", "--preset", "tiny", "--steps", "4", "--no-progress",
            "--no-eval", "--threads", "1"]
    assert main(base + ["--out", str(out), flag, "0.5"]) == 0
    assert read(CATokTokenizer.from_pretrained(out).config) == 0.5
    assert main(base + ["--out", str(tmp_path / "bad"), flag, bad]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()  # refused before anything is written


def test_train_extra_train_adds_training_episodes_and_keeps_the_held_out_ones(mt10, tmp_path, capsys):
    import json

    from catok.data import EpisodeData
    from catok.data.npz import write_npz

    base = ["train", "--data", "metaworld-mt10", "--preset", "tiny", "--steps", "2", "--no-progress",
            "--no-eval", "--threads", "1"]
    assert main(base + ["--out", str(tmp_path / "plain")]) == 0
    plain = json.loads((tmp_path / "plain" / "split.json").read_text())
    a = np.asarray(mt10.actions)
    first = plain["train"][:2]  # two training episodes, shifted: new episodes of the same kind
    rows = [a[mt10.episode_starts[e]:mt10.episode_ends[e]] + 0.01 for e in first]
    write_npz(tmp_path / "more.npz", EpisodeData(np.concatenate(rows), np.cumsum([len(r) for r in rows])))
    assert main(base + ["--out", str(tmp_path / "more"), "--extra-train", str(tmp_path / "more.npz")]) == 0
    assert "2 episodes of" in capsys.readouterr().out
    more = json.loads((tmp_path / "more" / "split.json").read_text())
    assert more["val"] == plain["val"]
    assert more["train"] == plain["train"] + [mt10.num_episodes, mt10.num_episodes + 1]
    v = plain["val"][0]  # a held-out episode given as training data is refused before anything is written
    write_npz(tmp_path / "leak.npz", EpisodeData(a[mt10.episode_starts[v]:mt10.episode_ends[v]],
                                                 [mt10.episode_ends[v] - mt10.episode_starts[v]]))
    assert main(base + ["--out", str(tmp_path / "bad"), "--extra-train", str(tmp_path / "leak.npz")]) == 2
    assert "repeat held-out episodes" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("value", ["0", "-3", "2.5", "many"])
def test_train_refuses_a_bad_num_tokens_naming_it(tmp_path, capsys, value):
    """A K that is not a positive int is refused before anything trains (0 was once read as "no
    override" and silently trained the preset's K)."""
    argv = ["train", "--data", "metaworld-mt10", "--preset", "tiny", "--out", str(tmp_path / "t"),
            "--steps", "2", "--no-progress", "--no-eval", "--num-tokens", value]
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    shown = value if value.lstrip("-").isdigit() else repr(value)
    assert f"--num-tokens must be a positive integer, got {shown}" in err
    assert not (tmp_path / "t").exists()


def test_train_refuses_a_bad_eval_max_chunks_naming_it(tmp_path, capsys):
    argv = ["train", "--data", "metaworld-mt10", "--preset", "tiny", "--out", str(tmp_path / "t"),
            "--steps", "2", "--no-progress", "--no-eval", "--eval-max-chunks", "0"]
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2 and "--eval-max-chunks must be a positive integer, got 0" in (
        capsys.readouterr().err)


def test_train_default_chooses_the_vocabulary_with_k_and_a_given_one_is_kept(tmp_path, capsys):
    """The default (no preset, no K, no codebook size): the vocabulary is one of sizing.VOCAB_SIZES,
    chosen with K on the validation episodes; config.json, sizing.json and the console agree. A
    codebook size given is kept, and K is chosen for it."""
    from catok import sizing
    from catok.data.npz import write_npz
    from catok.data.synthetic import generate

    data = tmp_path / "joint.npz"
    write_npz(data, generate("joint", num_episodes=30, seed=1))
    given = tmp_path / "given"
    assert main(["train", "--data", str(data), "--codebook-size", "1024", "--out", str(given),
                 "--steps", "2", "--no-progress", "--no-eval", "--eval-max-chunks", "64"]) == 0
    choice = json.loads((given / "sizing.json").read_text())
    assert json.loads((given / "config.json").read_text())["quantizer"]["codebook_size"] == 1024
    assert choice["codebook_size"] == 1024 and choice["vocabulary_reason"] == "1024 codes, as given"
    out = tmp_path / "t"
    assert main(["train", "--data", str(data), "--out", str(out),
                 "--steps", "2", "--no-progress", "--no-eval", "--eval-max-chunks", "64"]) == 0
    config = json.loads((out / "config.json").read_text())
    choice = json.loads((out / "sizing.json").read_text())
    assert config["quantizer"]["codebook_size"] == choice["codebook_size"] in sizing.VOCAB_SIZES
    assert config["num_tokens"] == choice["num_tokens"]
    assert [c["codebook_size"] for c in choice["vocabulary_candidates"]] == \
        [v for v in sizing.VOCAB_SIZES[:-1] if v <= choice["codebook_size"]]  # the largest has no cap test
    assert f"of {choice['codebook_size']} codes" in capsys.readouterr().out
