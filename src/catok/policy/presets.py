"""Named policy training settings: the paper's three VLA settings (Appendix A) and the CPU one.

The paper's settings are GPU-scale (4 x H100, pretrained 3-4B backbones); they are documented here
so a GPU run starts from the published numbers. ``cpu`` is what the closed-loop benchmarks on this
package's CPU machines use (a random tiny Llama). Batch sizes are global.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..presets import lookup
from .train import PolicyTrainConfig


@dataclass(frozen=True)
class PolicyPreset:
    name: str
    train: PolicyTrainConfig
    backbone: str  # what the paper used (or the CPU backbone name)
    description: str


POLICY_PRESETS: dict[str, PolicyPreset] = {
    p.name: p
    for p in (
        PolicyPreset(
            "libero",
            PolicyTrainConfig(steps=30_000, batch_size=32, lr=2.5e-5, weight_decay=1e-10, warmup_steps=1000),
            "pi0-FAST-base (PaliGemma 3B)",
            "paper, LIBERO: 30k steps, batch 32, lr 2.5e-5, weight decay 1e-10, 4 x H100",
        ),
        PolicyPreset(
            "bridge",
            PolicyTrainConfig(steps=60_000, batch_size=64, lr=1e-5, weight_decay=1e-8, warmup_steps=1000),
            "Qwen3-VL-4B-Instruct",
            "paper, SimplerEnv-Bridge: 60k steps, batch 64, lr 1e-5, weight decay 1e-8, 4 x H100",
        ),
        PolicyPreset(
            "robotwin",
            PolicyTrainConfig(steps=40_000, batch_size=32, lr=1e-5, weight_decay=1e-8, warmup_steps=1000),
            "Qwen3-VL-4B-Instruct",
            "paper, RoboTwin 2.0: 40k steps, batch 32, lr 1e-5, weight decay 1e-8, 4 x H100",
        ),
        PolicyPreset(
            "cpu",
            PolicyTrainConfig(steps=1000, batch_size=64, lr=1e-3, warmup_steps=100),
            "llama-tiny",
            "CPU closed-loop benchmarks: a random tiny Llama, 1000 steps, batch 64, lr 1e-3",
        ),
    )
}


def get_policy_preset(name: str) -> PolicyPreset:
    """Look a policy preset up by name; an unknown name raises ValueError suggesting the nearest."""
    return lookup(name, POLICY_PRESETS, "policy preset")
