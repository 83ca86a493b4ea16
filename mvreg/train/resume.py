"""Resuming: the checkpoint's config, with only the settings a resumed run may change."""

from __future__ import annotations

from typing import Any

from .. import training_config as C

# What a resumed run may change; everything else must match the checkpoint's configuration.
_RESUME_MUTABLE = {
    ("train", k)
    for k in ("steps", "out", "device", "log_every", "ckpt_every", "threads", "step_mode", "channels_last")
}


def apply_overrides_and_epochs(cfg: C.Config, overrides: dict[str, dict[str, Any]], source: str) -> C.Config:
    overrides = {s: dict(t) for s, t in overrides.items()}
    epochs = overrides.get("train", {}).pop("__epochs__", None)
    C.apply_overrides(cfg, overrides, source=source)
    if epochs is not None:
        n = epochs
        if not (isinstance(n, int) and n >= 1):
            raise C.ConfigError(f"--epochs must be a positive integer, got {n!r}")
        cfg.train.steps = n * cfg.train.steps_per_epoch
    return cfg


def resume_config(
    saved: dict[str, Any], overrides: dict[str, dict[str, Any]], file_data: dict[str, Any]
) -> C.Config:
    """The checkpoint's config with the allowed changes; any other requested change is an error."""
    cfg = C.from_dict(saved)
    requested = C.from_dict(saved)
    if file_data:
        C.apply_overrides(requested, file_data, source="config file")
    apply_overrides_and_epochs(requested, overrides, source="command line")
    changed = []
    for section in C._SECTIONS:
        a, b = getattr(cfg, section), getattr(requested, section)
        for key in vars(a):
            if getattr(a, key) == getattr(b, key):
                continue
            if (section, key) in _RESUME_MUTABLE:
                setattr(a, key, getattr(b, key))
            else:
                changed.append(
                    f"{section}.{key}: checkpoint {getattr(a, key)!r}, requested {getattr(b, key)!r}"
                )
    if changed:
        allowed = ", ".join(f"{s}.{k}" for s, k in sorted(_RESUME_MUTABLE))
        raise C.ConfigError(
            "a resumed run keeps its configuration, but these differ: "
            + "; ".join(changed)
            + f" (may change: {allowed})"
        )
    return cfg.validate()
