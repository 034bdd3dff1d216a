"""Image input: Meta-World rendering, images in the data, the vision tower, a PaliGemma folder."""

from __future__ import annotations

import argparse
import socket

import numpy as np
import pytest
import torch

from catok.baselines import make_tokenizer
from catok.data.episodes import EpisodeData
from catok.data.npz import read_npz, write_npz
from catok.policy import add_policy_parser
from catok.policy.compare import vision_options
from catok.policy.model import VLAPolicy, default_instructions, train_text_tokenizer
from catok.policy.rollout import evaluate_policy
from catok.policy.train import PolicyTrainConfig, build_training_set, train_policy, training_chunks
from catok.policy.vision import VISION_TOWERS, resolve_vision

pytest.importorskip("metaworld")

H, D, SIZE = 20, 4, 16


@pytest.fixture(scope="module")
def image_data(tmp_path_factory):
    """One rendered reach-v3 expert episode (16x16 corner camera) as EpisodeData, via a .npz file."""
    from catok.data.metaworld import generate_metaworld, save_npz

    arrays, summary = generate_metaworld("reach-v3", 1, seed=0, image_size=SIZE, progress=False)
    path = tmp_path_factory.mktemp("img") / "reach.npz"
    save_npz(path, arrays)
    assert summary["images"] == {"size": SIZE, "camera": "corner"}
    return read_npz(path)


@pytest.fixture(scope="module")
def bin_tok(image_data):
    return make_tokenizer("bin", H, D).fit(training_chunks(image_data, H).chunks())


def vision_policy(tok, data, seed=0) -> VLAPolicy:
    obs = np.asarray(data.observations, np.float32)
    return VLAPolicy.build(
        "llama-test",
        tok,
        state_mean=obs.mean(0),
        state_std=obs.std(0),
        seed=seed,
        **vision_options("siglip-test", data),
    )


def test_metaworld_images_recorded_without_changing_the_data(image_data):
    from catok.data.metaworld import generate_metaworld

    imgs = np.asarray(image_data.images)
    assert imgs.shape == (image_data.num_steps, SIZE, SIZE, 3) and imgs.dtype == np.uint8
    assert imgs.std() > 10  # a scene, not a blank buffer
    assert np.abs(np.diff(imgs.astype(np.int16), axis=0)).mean() > 0  # the arm moves
    plain, _ = generate_metaworld("reach-v3", 1, seed=0, progress=False)
    np.testing.assert_array_equal(plain["actions"], np.asarray(image_data.actions))  # rendering is passive
    assert "images" not in plain


def test_images_round_trip_and_bad_images_refused(image_data, tmp_path):
    write_npz(tmp_path / "x.npz", image_data)
    np.testing.assert_array_equal(read_npz(tmp_path / "x.npz").images, image_data.images)
    n = image_data.num_steps
    with pytest.raises(ValueError, match=r"images have shape .* expected \(" + str(n)):
        EpisodeData(image_data.actions, image_data.episode_ends, images=np.zeros((n - 1, 8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        EpisodeData(image_data.actions, image_data.episode_ends, images=np.zeros((n, 8, 8, 3), np.float32))
    from catok.data.metaworld import generate_metaworld

    with pytest.raises(ValueError, match="unknown Meta-World camera 'top'"):
        generate_metaworld("reach-v3", 1, image_size=16, camera="top", progress=False)


def test_vision_policy_trains_resumes_and_uses_the_image(bin_tok, image_data, tmp_path):
    torch.set_num_threads(1)
    pol = vision_policy(bin_tok, image_data)
    assert pol.config.vision["render_size"] == SIZE and pol.model.vision.count_tokens() == 4
    obs = np.asarray(image_data.observations[:2], np.float32)
    imgs = np.asarray(image_data.images[:2])
    # the image reaches the prefix: another image, other embeddings
    m = pol.model
    text = pol.encode_instructions(["reach", "reach"])
    a = m.embed_prefix(text, torch.from_numpy(obs), pol.suffix_ids, imgs)
    b = m.embed_prefix(text, torch.from_numpy(obs), pol.suffix_ids, imgs[::-1].copy())
    assert a.shape[1] == 4 + pol.config.max_text_tokens + 1 + len(pol.suffix_ids)
    assert not torch.allclose(a[0, :4], b[0, :4]) and torch.equal(a[:, 4:], b[:, 4:])
    with pytest.raises(ValueError, match="vision tower: pass images"):
        pol.generate_ids(["reach"], obs[:1])
    # gradients reach the vision tower
    ts = build_training_set(pol, image_data)
    loss = m(text, torch.from_numpy(obs), pol.suffix_ids, ts.targets[:2], torch.from_numpy(imgs))
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in m.vision.proj.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.vision.tower.parameters())
    m.zero_grad(set_to_none=True)
    # 2 steps + resume == 4 steps straight
    cfg = PolicyTrainConfig(steps=4, batch_size=4, log_every=1, save_every=2, warmup_steps=1)
    straight = train_policy(vision_policy(bin_tok, image_data), ts, cfg, tmp_path / "a", progress=False)
    train_policy(vision_policy(bin_tok, image_data), ts, cfg, tmp_path / "b", stop_after=2, progress=False)
    resumed = VLAPolicy.from_pretrained(tmp_path / "b" / "checkpoint")
    train_policy(resumed, ts, cfg, tmp_path / "b", resume=True, progress=False)
    for (k, v), (_, w) in zip(
        straight.policy.model.state_dict().items(), resumed.model.state_dict().items(), strict=True
    ):
        assert torch.equal(v, w), k
    loaded = VLAPolicy.from_pretrained(tmp_path / "a")
    ids = loaded.generate_ids(["reach"], obs[:1], imgs[:1])
    assert torch.equal(ids, straight.policy.generate_ids(["reach"], obs[:1], imgs[:1]))
    c = loaded.config
    assert ((ids >= c.action_offset) & (ids < c.action_offset + c.action_vocab_size)).all()


def test_state_only_data_refused_for_a_vision_policy(bin_tok, image_data, mt10):
    pol = vision_policy(bin_tok, image_data)
    with pytest.raises(ValueError, match="has no images but the policy has a vision tower"):
        build_training_set(pol, mt10)
    with pytest.raises(ValueError, match="needs images in the data"):
        vision_options("siglip-test", mt10)
    with pytest.raises(ValueError, match="unknown vision tower 'vit'"):
        resolve_vision("vit")


def test_vision_closed_loop_episode(bin_tok, image_data):
    pol = vision_policy(bin_tok, image_data)
    r = evaluate_policy(pol, ["reach-v3"], 1, max_steps=12, latency_chunks=2)
    assert r["robustness"]["chunks"] == 2 and r["rollout"]["render_s"] > 0
    assert r["latency_ms"]["total"] > 0 and r["success"]["mean"] in (0.0, 1.0)  # one episode: 0 or 1


def test_paligemma_folder_is_split_into_tower_projector_and_lm(bin_tok, image_data, tmp_path):
    """A local (random, tiny) PaliGemma folder as the backbone: the same image features and logits."""
    from transformers import AutoConfig, AutoModelForImageTextToText

    torch.manual_seed(0)
    text = train_text_tokenizer(default_instructions(), 300)
    vocab = len(text) + 1
    cfg = AutoConfig.for_model(
        "paligemma",
        vision_config={**VISION_TOWERS["siglip-test"], "projection_dim": 32},
        text_config={
            "model_type": "gemma",
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_hidden_layers": 1,
            "num_attention_heads": 2,
            "num_key_value_heads": 1,
            "head_dim": 16,
            "vocab_size": vocab,
        },
        projection_dim=32,
        image_token_index=vocab - 1,
        vocab_size=vocab,
    )
    AutoModelForImageTextToText.from_config(cfg).save_pretrained(tmp_path / "pg")
    text.save_pretrained(tmp_path / "pg")
    obs = np.asarray(image_data.observations, np.float32)
    pol = VLAPolicy.build(
        tmp_path / "pg", bin_tok, state_mean=obs.mean(0), state_std=obs.std(0), image_size=SIZE
    )
    assert pol.config.backbone["model_type"] == "gemma" and pol.config.action_offset == vocab
    ref = AutoModelForImageTextToText.from_pretrained(tmp_path / "pg").eval()
    imgs = np.asarray(image_data.images[:2])
    px = pol.model.vision.pixel_values(imgs)
    with torch.no_grad():
        torch.testing.assert_close(
            pol.model.vision(imgs), ref.get_image_features(pixel_values=px).pooler_output
        )
        x = torch.randn(2, 5, 32)
        torch.testing.assert_close(
            pol.model.backbone.eval()(inputs_embeds=x).logits[..., :vocab], ref(inputs_embeds=x).logits
        )
    ts = build_training_set(pol, image_data)
    train_policy(
        pol,
        ts,
        PolicyTrainConfig(steps=1, batch_size=2, log_every=1, save_every=1),
        tmp_path / "p",
        progress=False,
    )
    again = VLAPolicy.from_pretrained(tmp_path / "p")
    assert torch.equal(
        again.generate_ids(["reach"], obs[:1], imgs[:1]), pol.generate_ids(["reach"], obs[:1], imgs[:1])
    )


def test_cli_train_with_vision(image_data, tmp_path, capsys):
    from catok.policy.cli import cmd_policy_train

    write_npz(tmp_path / "d.npz", image_data)
    parser = argparse.ArgumentParser()
    add_policy_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        [
            "policy",
            "train",
            "--tokenizer",
            "bin",
            "--data",
            str(tmp_path / "d.npz"),
            "--out",
            str(tmp_path / "p"),
            "--backbone",
            "llama-test",
            "--vision",
            "siglip-test",
            "--steps",
            "2",
            "--batch-size",
            "4",
            "--no-progress",
        ]
    )
    assert cmd_policy_train(args) == 0
    assert "vision=siglip_vision_model" in capsys.readouterr().out
    assert (
        VLAPolicy.from_pretrained(tmp_path / "p").config.vision["tower"]["model_type"]
        == "siglip_vision_model"
    )


def free_port() -> int:
    """A TCP port that is free on 127.0.0.1 now (the OS picks it), for torchrun's rendezvous."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_vision_policy_training(two_ranks):
    """torchrun with 2 CPU processes (gloo) through Accelerate: a vision policy's ranks stay identical."""
    out, v0, v1 = two_ranks(
        "import sys, numpy as np, torch\n"
        "torch.set_num_threads(1)\n"
        "import torch.distributed as dist\n"
        "from catok.baselines import make_tokenizer\n"
        "from catok.data.episodes import EpisodeData\n"
        "from catok.policy.compare import vision_options\n"
        "from catok.policy.model import VLAPolicy\n"
        "from catok.policy.train import PolicyTrainConfig, build_training_set, train_policy\n"
        "from catok.policy.train import training_chunks\n"
        "rng = np.random.default_rng(0)\n"
        "n = 120\n"
        "d = EpisodeData(rng.uniform(-1, 1, (n, 4)).astype(np.float32), [60, 120],\n"
        "    observations=rng.normal(size=(n, 39)).astype(np.float32),\n"
        "    images=rng.integers(0, 256, (n, 16, 16, 3), dtype=np.uint8),\n"
        "    task_names=['reach-v3', 'push-v3'])\n"
        "tok = make_tokenizer('bin', 20, 4).fit(training_chunks(d, 20).chunks())\n"
        "pol = VLAPolicy.build('llama-test', tok, **vision_options('siglip-test', d))\n"
        "cfg = PolicyTrainConfig(steps=3, batch_size=4, log_every=1, save_every=3, warmup_steps=1)\n"
        "train_policy(pol, build_training_set(pol, d), cfg, sys.argv[1], progress=False)\n"
        "vec = torch.cat([t.detach().flatten() for t in pol.model.state_dict().values()])\n"
        "torch.save(vec, f'{sys.argv[1]}/vec{dist.get_rank()}_of{dist.get_world_size()}.pt')\n",
        free_port(),
    )
    assert torch.equal(v0, v1)
    saved = VLAPolicy.from_pretrained(out)
    assert torch.equal(torch.cat([t.flatten() for t in saved.model.state_dict().values()]), v0)


def test_camera_frames_figure(image_data, tmp_path, mt10):
    from catok.plots import camera_frames

    path = camera_frames(image_data, tmp_path / "frames.png")
    assert path.stat().st_size > 1000
    with pytest.raises(ValueError, match="has no images"):
        camera_frames(mt10, tmp_path / "none.png")
