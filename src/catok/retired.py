"""Options that lost their experiment and left the code, and how a saved config.json naming one loads.

Each is listed with the value that is the behaviour kept: a config.json that names one at that
value loads (the field is dropped); any other value is refused, naming the option and what to do,
since this code can no longer build what the folder describes (docs/recipe.md, "Retired options").
"""

from __future__ import annotations

from typing import Any

RETIRED_LAST_COMMIT = "e1e1ac9"
RETIRED: dict[tuple[str, str], Any] = {
    ("", "decode_x0"): "zeros",
    ("quantizer", "center"): False,
    ("quantizer", "reassign_after_update"): True,
    ("loss", "t_zero_fraction"): 0.0,
    ("loss", "t_loc"): 0.0,  # read only by the non-uniform draws of t_sampling
    ("loss", "t_scale"): 1.0,
    ("loss", "t_sampling"): "uniform",
    ("loss", "norm"): "l1",
}
RETIRED_KINDS = ("fsq", "rvq")
# The linear code's fields of config.json before its fitted state moved beside the normalizer:
# absent or off in every other tokenizer; on, the folder is refused with what to do.
LINEAR_CODE_FIELDS = {"linear_code": False, "linear_code_margin": 0.0, "token_levels": [],
                      "allocate_levels": False, "discrete_patterns": False, "discrete_dims": []}


def _retired_error(name: str, value: Any) -> ValueError:
    return ValueError(
        f"config.json sets {name}={value!r}, a retired option this version of catok cannot build "
        f"(it last existed in commit {RETIRED_LAST_COMMIT}; docs/recipe.md, \"Retired options\"): "
        "retrain the tokenizer with a current preset, or load it with catok at that commit"
    )


def drop_retired(data: dict[str, Any]) -> dict[str, Any]:
    """``data`` (a config.json's fields) without the retired options at their kept values; a retired
    option at any other value raises ValueError naming it."""
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    kind = data.get("quantizer", {}).get("kind") if isinstance(data.get("quantizer"), dict) else None
    if kind in RETIRED_KINDS:
        raise _retired_error("quantizer.kind", kind)
    quantizer = data.get("quantizer")
    if isinstance(quantizer, dict):
        for name, off in LINEAR_CODE_FIELDS.items():
            if name in quantizer and quantizer.pop(name) != off:
                raise ValueError(
                    f"config.json sets quantizer.{name}: it was written by an older catok that kept the "
                    "linear code's fitted state in config.json; this version keeps it in lincode.json "
                    "beside the normalizer and cannot convert it. Retrain the tokenizer "
                    "(catok train --preset small-lin ...)"
                )
    loss = data.get("loss")
    uniform = not isinstance(loss, dict) or loss.get("t_sampling", "uniform") == "uniform"
    for (section, name), kept in RETIRED.items():
        holder = data if not section else data.get(section)
        if not isinstance(holder, dict) or name not in holder:
            continue
        value = holder.pop(name)
        if name in ("t_loc", "t_scale") and uniform:  # the uniform draw never read them
            continue
        if value != kept:
            raise _retired_error(f"{section}.{name}" if section else name, value)
    return data
