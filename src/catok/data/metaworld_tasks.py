"""Meta-World v3 task names: the MT10 and MT50 suites, an English instruction per task, and the
resolution of a task specification (``"mt10"``, ``"reach,push"``) into task names."""

from __future__ import annotations

import difflib
from collections.abc import Sequence

# Verified against metaworld==3.1.1: ``metaworld.MT10().train_classes`` (same order).
MT10_TASKS: tuple[str, ...] = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)

# Verified against metaworld==3.1.1: ``metaworld.MT50().train_classes`` (same order), which also
# equals the key set of ``metaworld.policies.ENV_POLICY_MAP``.
MT50_TASKS: tuple[str, ...] = (
    "assembly-v3",
    "basketball-v3",
    "bin-picking-v3",
    "box-close-v3",
    "button-press-topdown-v3",
    "button-press-topdown-wall-v3",
    "button-press-v3",
    "button-press-wall-v3",
    "coffee-button-v3",
    "coffee-pull-v3",
    "coffee-push-v3",
    "dial-turn-v3",
    "disassemble-v3",
    "door-close-v3",
    "door-lock-v3",
    "door-open-v3",
    "door-unlock-v3",
    "hand-insert-v3",
    "drawer-close-v3",
    "drawer-open-v3",
    "faucet-open-v3",
    "faucet-close-v3",
    "hammer-v3",
    "handle-press-side-v3",
    "handle-press-v3",
    "handle-pull-side-v3",
    "handle-pull-v3",
    "lever-pull-v3",
    "pick-place-wall-v3",
    "pick-out-of-hole-v3",
    "pick-place-v3",
    "plate-slide-v3",
    "plate-slide-side-v3",
    "plate-slide-back-v3",
    "plate-slide-back-side-v3",
    "peg-insert-side-v3",
    "peg-unplug-side-v3",
    "soccer-v3",
    "stick-push-v3",
    "stick-pull-v3",
    "push-v3",
    "push-wall-v3",
    "push-back-v3",
    "reach-v3",
    "reach-wall-v3",
    "shelf-place-v3",
    "sweep-into-v3",
    "sweep-v3",
    "window-open-v3",
    "window-close-v3",
)

TASK_DESCRIPTIONS: dict[str, str] = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "dunk the basketball into the basket",
    "bin-picking-v3": "pick the puck from one bin and place it into the other bin",
    "box-close-v3": "grasp the lid and close the box with it",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "bypass the wall and press the button from the top",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "bypass the wall and press the button",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "rotate the dial 180 degrees",
    "disassemble-v3": "pick the nut off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door by rotating the lock clockwise",
    "door-open-v3": "open the door",
    "door-unlock-v3": "unlock the door by rotating the lock counter-clockwise",
    "hand-insert-v3": "insert the gripper into the hole",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "pull the drawer open",
    "faucet-open-v3": "rotate the faucet counter-clockwise to open it",
    "faucet-close-v3": "rotate the faucet clockwise to close it",
    "hammer-v3": "hammer the nail into the wall",
    "handle-press-side-v3": "press the handle down sideways",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up sideways",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "pick-place-wall-v3": "pick up the puck, bypass the wall and place it at the goal",
    "pick-out-of-hole-v3": "pick the puck up out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "plate-slide-v3": "slide the plate into the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the cabinet",
    "plate-slide-back-v3": "slide the plate back out of the cabinet",
    "plate-slide-back-side-v3": "slide the plate sideways out of the cabinet",
    "peg-insert-side-v3": "insert the peg sideways into the hole",
    "peg-unplug-side-v3": "unplug the peg sideways",
    "soccer-v3": "kick the soccer ball into the goal",
    "stick-push-v3": "grasp the stick and push the box with it",
    "stick-pull-v3": "grasp the stick and pull the box with it",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "bypass the wall and push the puck to the goal",
    "push-back-v3": "push the puck back to the goal",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "bypass the wall and reach the goal position",
    "shelf-place-v3": "pick up the puck and place it onto the shelf",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
}

_SUITES: dict[str, tuple[str, ...]] = {"mt10": MT10_TASKS, "mt50": MT50_TASKS}
_VERSION_SUFFIX = "-v3"


def resolve_tasks(spec: str | Sequence[str]) -> list[str]:
    """Resolve a task specification into a list of Meta-World v3 task names.

    Args:
        spec: ``"mt10"``, ``"mt50"``, a comma-separated string of task names, or a sequence of
            such strings. Names may be given with or without the ``"-v3"`` suffix
            (``"reach"`` -> ``"reach-v3"``); matching is case-insensitive. Duplicates are dropped
            (first occurrence wins).

    Returns:
        The task names, in the given order (suite order for ``"mt10"`` / ``"mt50"``).

    Raises:
        ValueError: If the specification is empty or names an unknown task; the message names the
            bad entry and suggests the nearest valid task name.
    """
    items = spec.split(",") if isinstance(spec, str) else [part for s in spec for part in str(s).split(",")]
    resolved: list[str] = []
    for raw in items:
        name = raw.strip().lower()
        if not name:
            continue
        if name in _SUITES:
            candidates: Sequence[str] = _SUITES[name]
        else:
            full = name if name.endswith(_VERSION_SUFFIX) else name + _VERSION_SUFFIX
            if full not in TASK_DESCRIPTIONS:
                matches = difflib.get_close_matches(full, MT50_TASKS, n=1, cutoff=0.0)
                hint = f"; did you mean {matches[0]!r}?" if matches else ""
                raise ValueError(
                    f"unknown Meta-World task {raw.strip()!r}{hint} "
                    "(valid: 'mt10', 'mt50' or any v3 task name of MT50)"
                )
            candidates = (full,)
        resolved.extend(t for t in candidates if t not in resolved)
    if not resolved:
        raise ValueError(f"empty Meta-World task specification: {spec!r}")
    return resolved
