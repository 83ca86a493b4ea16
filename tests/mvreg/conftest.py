"""Fixtures shared by the registration and evaluation tests: tiny trained checkpoints (a few steps of
``mvreg.train`` on a 32³ phantom) — enough to exercise the coarse stage end to end, not to be accurate."""

import pytest

from mvreg.train import build_parser, config_from_args, train

TINY = [
    "--device",
    "cpu",
    "--batch-size",
    "2",
    "--views",
    "2",
    "--image-size",
    "32",
    "--val-samples",
    "2",
    "--steps-per-epoch",
    "2",
    "--log-every",
    "1",
    "--set",
    "data.phantom_shape=32,32,32",
    "--set",
    "model.hidden=16",
    "--set",
    "optim.warmup_steps=1",
]


def tiny_train(out, *extra, steps=2):
    args = build_parser().parse_args([*TINY, "--out", str(out), "--steps", str(steps), *extra])
    train(config_from_args(args))
    return out / "model.pt"


@pytest.fixture(scope="session")
def tiny_models(tmp_path_factory):
    """``{"cross", "single", "diffpose", "fixed"}`` → model.pt paths of 2-step runs on the 32³ phantom (seed 0);
    ``single`` is our ablation (no cross term), ``diffpose`` DiffPose's recipe (one view, linear heads)."""
    root = tmp_path_factory.mktemp("tiny_models")
    return {
        "cross": tiny_train(root / "cross"),
        "single": tiny_train(root / "single", "--single-view", "ablation"),
        "diffpose": tiny_train(root / "diffpose", "--single-view", "--views", "1", "--set", "model.hidden=0"),
        "fixed": tiny_train(root / "fixed", "--mode", "fixed"),
    }
