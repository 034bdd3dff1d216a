"""CATok inside LeRobot, with LeRobot's own code: its ``ActionTokenizerProcessorStep`` loads a CATok
folder and tokenizes a transition, its pipeline saves and reloads the step, and a dataset written
by its ``LeRobotDataset`` is read by ``catok.data`` as LeRobot reads it.

Needs lerobot (the LeRobot environment of ``scripts/test.sh``: lerobot 0.4.4, torch 2.10,
transformers 4.57); skipped elsewhere. Nothing is downloaded: the language tokenizer is built here.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # before lerobot / huggingface_hub read it

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

pytest.importorskip("lerobot", reason="needs lerobot: scripts/test.sh builds its environment, .venv-lerobot")

from catok import CATokProcessor, CATokTokenizer  # noqa: E402
from catok.data import load_data  # noqa: E402
from catok.data.episodes import ChunkDataset  # noqa: E402

SHIPPED = "metaworld-mt10"
LM_VOCAB = 8192


@pytest.fixture(scope="module", autouse=True)
def hf_modules(tmp_path_factory):
    """transformers copies remote-code modules into HF_MODULES_CACHE: keep them out of the home folder."""
    from transformers import dynamic_module_utils

    old = dynamic_module_utils.HF_MODULES_CACHE
    dynamic_module_utils.HF_MODULES_CACHE = str(tmp_path_factory.mktemp("hf_modules"))
    yield
    dynamic_module_utils.HF_MODULES_CACHE = old


@pytest.fixture(scope="module")
def lm_folder(tmp_path_factory):
    """A small character-level language tokenizer (bos/eos like PaliGemma's), built locally."""
    from tokenizers import Regex, Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    special = ["<pad>", "<eos>", "<bos>", "<unk>"]
    chars = sorted(set("Action: |abcdefghijklmnopqrstuvwxyz0123456789,.;"))
    names = special + chars + [f"<unused{i}>" for i in range(LM_VOCAB - len(special) - len(chars))]
    vocab = {t: i for i, t in enumerate(names)}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Split(Regex("."), behavior="isolated")
    tok.post_processor = processors.TemplateProcessing(single="$A <eos>", special_tokens=[("<eos>", 1)])
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<bos>", eos_token="<eos>",
                                   pad_token="<pad>", unk_token="<unk>")
    folder = tmp_path_factory.mktemp("lm") / "char-lm"
    fast.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def catok_folder(tmp_path_factory):
    return CATokProcessor.from_pretrained(SHIPPED).save_pretrained(tmp_path_factory.mktemp("catok") / SHIPPED)


@pytest.fixture(scope="module")
def chunks():
    data = load_data("metaworld-mt10")
    ds = ChunkDataset(data, None, 20, 97)
    return ds.chunks()[:6]  # (6, 20, 4) raw actions


def _step(action_tokenizer_name, lm_folder):
    from lerobot.processor.tokenizer_processor import ActionTokenizerProcessorStep

    return ActionTokenizerProcessorStep(action_tokenizer_name=str(action_tokenizer_name),
                                        paligemma_tokenizer_name=str(lm_folder))


def _tokenize(step, chunks):
    from lerobot.processor import TransitionKey
    from lerobot.processor.converters import create_transition
    from lerobot.utils.constants import ACTION_TOKEN_MASK, ACTION_TOKENS

    out = step(create_transition(action=torch.from_numpy(chunks)))
    data = out[TransitionKey.COMPLEMENTARY_DATA]
    return data[ACTION_TOKENS], data[ACTION_TOKEN_MASK]


def test_action_tokenizer_step_runs_catok_and_its_ids_decode(catok_folder, lm_folder, chunks):
    from transformers import AutoTokenizer

    step = _step(catok_folder, lm_folder)
    assert isinstance(step.action_tokenizer, CATokProcessor)  # AutoProcessor, trust_remote_code
    tokens, mask = _tokenize(step, chunks)
    tok = CATokTokenizer.from_pretrained(catok_folder)
    k = tok.num_tokens
    lm = AutoTokenizer.from_pretrained(lm_folder)
    prefix = [lm.bos_token_id, *lm.encode("Action: ", add_special_tokens=False)]
    suffix = lm.encode("|")  # "|" and eos
    n = len(prefix) + k + len(suffix)
    assert tokens.shape == mask.shape == (len(chunks), step.max_action_tokens)
    # Fixed length: every chunk takes the same n positions, far below the padding limit.
    assert mask.sum(1).tolist() == [n] * len(chunks) and n < step.max_action_tokens
    assert (tokens[:, : len(prefix)] == torch.tensor(prefix)).all()
    assert (tokens[:, len(prefix) + k : n] == torch.tensor(suffix)).all()
    assert (tokens[:, n:] == 0).all()
    lm_ids = tokens[:, len(prefix) : len(prefix) + k]
    ids = lm.vocab_size - 1 - step.fast_skip_tokens - lm_ids  # LeRobot's map, inverted
    assert lm.vocab_size == LM_VOCAB and ids.min() >= 0 and ids.max() < tok.vocab_size
    np.testing.assert_array_equal(ids.numpy(), tok.encode(chunks))
    decoded = step.action_tokenizer.decode(ids, time_horizon=20, action_dim=4)
    np.testing.assert_array_equal(decoded, tok.decode(ids.numpy()))
    assert np.abs(decoded - chunks).mean() < 0.1  # a real reconstruction, not zeros


def test_pipeline_saves_and_reloads_the_step(catok_folder, lm_folder, chunks, tmp_path):
    from lerobot.processor import DataProcessorPipeline
    from lerobot.processor.converters import identity_transition

    step = _step(catok_folder, lm_folder)
    pipe = DataProcessorPipeline(steps=[step], name="catok_actions", to_transition=identity_transition,
                                 to_output=identity_transition)
    pipe.save_pretrained(tmp_path / "pipeline")
    saved = step.action_tokenizer.save_pretrained(tmp_path / "pipeline" / "action_tokenizer")
    assert (saved / "processing_catok.py").is_file() and (saved / "README.md").is_file()
    overrides = {"action_tokenizer_processor": {"action_tokenizer_name": str(saved),
                                                "paligemma_tokenizer_name": str(lm_folder)}}
    loaded = DataProcessorPipeline.from_pretrained(
        tmp_path / "pipeline", config_filename="catok_actions.json", overrides=overrides,
        to_transition=identity_transition, to_output=identity_transition,
    )
    (again,) = loaded.steps
    assert isinstance(again.action_tokenizer, CATokProcessor)
    assert again.action_tokenizer_name == str(saved) and again.max_action_tokens == step.max_action_tokens
    for a, b in zip(_tokenize(step, chunks), _tokenize(again, chunks), strict=True):
        assert torch.equal(a, b)


def _write_lerobot_dataset(root, lengths, seed=0):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "action": {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "grip"]},
        "observation.state": {"dtype": "float32", "shape": (6,), "names": [f"s{i}" for i in range(6)]},
    }
    ds = LeRobotDataset.create(repo_id="local/catok-test", fps=10, features=features, root=root,
                               use_videos=False)
    rng = np.random.default_rng(seed)
    for e, n in enumerate(lengths):
        for _ in range(n):
            ds.add_frame({"action": rng.uniform(-1, 1, 4).astype(np.float32),
                          "observation.state": rng.normal(size=6).astype(np.float32),
                          "task": f"task {e % 2}"})
        ds.save_episode()
    ds.finalize()
    return LeRobotDataset("local/catok-test", root=root)  # LeRobot's own reader


def test_lerobot_written_dataset_reads_as_lerobot_reads_it(tmp_path):
    lengths = [7, 30, 5, 22]
    theirs = _write_lerobot_dataset(tmp_path / "ds", lengths)
    assert theirs.meta.info["codebase_version"].startswith("v3")
    ours = load_data(tmp_path / "ds", state_key="observation.state")  # what `catok train --data` calls
    hf = theirs.hf_dataset.with_format("numpy")
    np.testing.assert_array_equal(ours.actions, np.stack(hf["action"]))
    np.testing.assert_array_equal(ours.observations, np.stack(hf["observation.state"]))
    eps = theirs.meta.episodes
    np.testing.assert_array_equal(ours.episode_starts, np.asarray(eps["dataset_from_index"]))
    np.testing.assert_array_equal(ours.episode_ends, np.asarray(eps["dataset_to_index"]))
    assert ours.episode_lengths.tolist() == lengths
    np.testing.assert_array_equal(ours.extra["episode_index"], np.asarray(eps["episode_index"]))
    assert ours.instructions.tolist() == ["task 0", "task 1", "task 0", "task 1"]
    # A chunk of every episode, from LeRobot's own frames, equals catok's chunk of it.
    ds = ChunkDataset(ours, None, 5)
    first = ds.chunks(np.cumsum([0] + [n for n in lengths[:-1]]))  # the first chunk of each episode
    for e, start in enumerate(np.asarray(eps["dataset_from_index"])):
        frames = np.stack([np.asarray(theirs[int(start) + t]["action"]) for t in range(5)])
        np.testing.assert_array_equal(first[e], frames)


def test_catok_train_on_a_lerobot_dataset_with_lerobot_options(tmp_path):
    from catok.cli import main

    theirs = _write_lerobot_dataset(tmp_path / "ds", [40, 35, 50, 45, 38, 42, 47, 41, 39, 44])
    out = tmp_path / "tok"
    rc = main(["train", "--data", str(tmp_path / "ds"), "--preset", "tiny", "--steps", "3", "--out", str(out),
               "--no-progress", "--no-eval", "--state-key", "observation.state", "--encoded-dims", "0:2,3:4",
               "--relative-dims", "0,1", "--normalization-mode", "min_max"])
    assert rc == 0
    proc = CATokProcessor.from_pretrained(out)
    t = proc.tokenizer.action_transform
    assert (t.encoded_dims, t.relative_dims, t.normalization_mode) == ((0, 1, 3), (0, 1), "MIN_MAX")
    assert proc.action_dim == 3 and (out / "action_transform.json").is_file()
    saved = proc.save_pretrained(tmp_path / "proc")  # the folder LeRobot's step loads
    card = (saved / "README.md").read_text()
    assert "dims 0,1,3 of 4; relative to `observation.state` on dims 0,1" in card and "MIN_MAX" in card
    assert CATokProcessor.from_pretrained(saved).tokenizer.action_transform == t
    hf = theirs.hf_dataset.with_format("numpy")
    actions, state = np.stack(hf["action"])[:20], np.stack(hf["observation.state"])[0]
    ids = proc(actions[None], state=state[None])  # absolute dataset actions, all 4 dims
    relative = actions[:, [0, 1, 3]] - np.r_[state[:2], 0.0]
    np.testing.assert_array_equal(np.asarray(ids), proc.tokenizer.encode(relative[None]))
    back = proc.decode(ids, state=state[None])
    np.testing.assert_allclose(back - proc.decode(ids), np.broadcast_to(np.r_[state[:2], 0.0], back.shape),
                               atol=1e-6)
