"""The tokenizers that ship inside the package: they load offline by name and reproduce their cards."""

import json

import numpy as np
import pytest
import torch

from catok import CATokTokenizer, metrics
from catok.data import load_data
from catok.data.episodes import ChunkDataset
from catok.pretrained import resolve, shipped_names
from catok.processor import CATokProcessor

SHIPPED = {"metaworld-mt10": 36, "metaworld-mt10-k8": 8, "metaworld-mt10-2h": 16, "metaworld-mt10-k8-2h": 8}


def test_every_tokenizer_ships():
    assert set(SHIPPED) <= set(shipped_names())


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_tokenizer_loads_by_name_and_reproduces_its_card(name):
    tok = CATokTokenizer.from_pretrained(name)
    assert tok.num_tokens == SHIPPED[name] and tok.action_dim == 4 and tok.horizon == 20
    folder = resolve(name)
    card = json.loads((folder / "eval.json").read_text())
    assert "held-out" in (folder / "README.md").read_text().lower()
    data = load_data("metaworld-mt10")
    val = json.loads((folder / "split.json").read_text())["val"]
    chunks = ChunkDataset(data, np.asarray(val), tok.horizon).chunks()
    x = tok.normalizer.normalize(torch.from_numpy(chunks))
    ids = tok.encode_normalized(x)
    pred = tok.decode_normalized(ids, num_steps=1)
    rec = metrics.reconstruction_metrics(pred.numpy(), x.numpy())
    assert rec["vrr"]["0.02"] == pytest.approx(card["vrr"]["0.02"], abs=1e-9)  # what `catok eval` wrote
    assert rec["mse"] == pytest.approx(card["mse"], rel=1e-4)
    proc = CATokProcessor.from_pretrained(name)  # the processor gives the same ids and chunks
    assert np.array_equal(np.asarray(proc(chunks[:32])), ids[:32].numpy())
    np.testing.assert_array_equal(proc.decode(ids[:32].numpy()), tok.decode(ids[:32].numpy()))
