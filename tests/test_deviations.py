"""docs/deviations.md names every preset field that differs from the paper's method, and only those.

The reference for the paper's method is the ``libero`` preset: the paper's Appendix A setting, with
every beyond-the-paper option off. ``bridge`` and ``robotwin`` are the same method with the paper's own
H, K and step counts, so their reference is ``libero`` with those values. The config dataclasses are
walked generically, so a field added to a config and set by a preset must get a row, and a field that
leaves the code makes its row fail here until the row goes too.
"""

import dataclasses
import re
from pathlib import Path

import pytest

from catok.presets import PRESETS

ROOT = Path(__file__).resolve().parents[1]
DEVIATIONS = ROOT / "docs" / "deviations.md"
RECIPE = ROOT / "docs" / "recipe.md"

# The paper's Appendix A, per benchmark: the values its presets must hold.
PAPER = {
    "libero": {"horizon": 20, "num_tokens": 16, "train.steps": 300_000},
    "bridge": {"horizon": 10, "num_tokens": 16, "train.steps": 300_000},
    "robotwin": {"horizon": 20, "num_tokens": 32, "train.steps": 200_000},
}
PAPER_ALL = {
    "quantizer.codebook_size": 4096, "quantizer.code_dim": 16, "train.batch_size": 512, "train.lr": 1e-4,
    "train.weight_decay": 1e-2, "train.warmup_steps": 1000, "quantizer.kind": "vq",
    "decoder.conditional_annealing": True, "decoder.objective": "flow", "decoder.prediction": "velocity",
}
# Not the method: how often a run logs, validates and saves, its seed, and the data's action dim.
NOT_METHOD = {"action_dim", "train.eval_every", "train.save_every", "train.log_every", "train.seed"}


def flatten(obj, prefix: str = "") -> dict:
    """Every leaf field of a (nested) config dataclass, by dotted path."""
    out = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            out.update(flatten(value, f"{prefix}{f.name}."))
        else:
            out[f"{prefix}{f.name}"] = value
    return out


def preset_fields(name: str) -> dict:
    p = PRESETS[name]
    return {**flatten(p.model), **flatten(p.train, "train.")}


def reference(name: str) -> dict:
    return {**preset_fields("libero"), **PAPER.get(name, {})}


def differing(name: str) -> set[str]:
    ref, mine = reference(name), preset_fields(name)
    return {k for k, v in mine.items() if k not in NOT_METHOD and ref.get(k) != v}


def table_rows() -> dict[str, set[str] | str]:
    """field path -> the presets its row names (or "all"), from the first table of deviations.md."""
    rows = {}
    for line in DEVIATIONS.read_text().splitlines():
        m = re.match(r"\| `([a-z0-9_.]+)` \| ([^|]+) \|", line)
        if m:
            cell = m.group(2).strip()
            rows[m.group(1)] = "all" if cell == "all" else set(re.findall(r"`([a-z0-9-]+)`", cell))
    return rows


def retired() -> list[tuple[str, str | None]]:
    """(field path, retired value or None for the whole field) from recipe.md's Retired options."""
    text = RECIPE.read_text().split("## Retired options", 1)[1]
    out = []
    for line in text.splitlines():
        if line.startswith("| `"):
            for item in re.findall(r"`([a-z0-9_.]+)(?:=\"([^\"]+)\")?`", line.split(" | ")[0]):
                out.append((item[0], item[1] or None))
    return out


def is_retired(path: str, value) -> bool:
    return any(p == path and (v is None or v == value) for p, v in retired())


@pytest.mark.parametrize("name", sorted(PAPER))
def test_paper_presets_hold_the_papers_values(name):
    fields = preset_fields(name)
    for key, value in {**PAPER_ALL, **PAPER[name]}.items():
        assert fields[key] == value, f"{name}: {key} is {fields[key]!r}, the paper's is {value!r}"
    assert differing(name) == set()


def test_the_table_parses():
    rows = table_rows()
    assert len(rows) > 10
    assert retired(), "recipe.md has no Retired options table"


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_differing_field_is_in_deviations(name):
    rows = table_rows()
    fields = preset_fields(name)
    missing = [
        path for path in sorted(differing(name))
        if not is_retired(path, fields[path])
        and not (path in rows and (rows[path] == "all" or name in rows[path]))
    ]
    assert not missing, f"preset {name!r}: fields that differ from the paper, not in deviations.md: {missing}"


def test_every_row_is_a_field_and_names_only_presets_that_differ():
    all_fields = set(preset_fields("libero"))
    for path, presets in table_rows().items():
        assert path in all_fields, f"deviations.md has a row for {path!r}, which is no config field"
        if presets == "all":
            continue
        for name in presets:
            assert name in PRESETS, f"deviations.md row {path!r} names unknown preset {name!r}"
            assert path in differing(name), (
                f"deviations.md row {path!r} names {name!r}, where it equals the paper's value"
            )
