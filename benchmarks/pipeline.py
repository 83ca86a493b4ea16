"""The whole pipeline on X-rays whose physics differ from the training DRRs: regressor → fine registration.

For a trained cross-view checkpoint (``--checkpoint``; without one, a short training on the built-in phantom made
here first, stated in the output and the JSON), ``--pairs`` random pairs of simulated X-rays of the checkpoint's
CT are made with another physics than the DRRs': by default physical attenuation (μ) with Beer–Lambert instead
of the training's bone-weighted density (``--sim-intensity``), bone contrast ``--sim-bone``, Poisson noise (``--photons``), detector blur
(``--blur``), a gamma and contrast change (``--gamma``, ``--contrast``) and collimator shutters
(``--collimation``), as :mod:`mvreg.degrade` makes them. The regressor predicts each view's pose from its X-ray;
the fine registration (``--preset``, by default ``rig`` for a fixed PA + LAT checkpoint and ``temporal``
otherwise; any registration option after ``--``) refines it with DRRs of
``--drr-intensity`` at bone contrast ``--bone-multiplier`` (by default μ at 1: another bone contrast than the
X-rays'). The run is ``python -m mvreg.evaluate`` on these settings; this script adds the distributions:

- per stage (coarse = the regressor's estimate, fine = after refinement): the 3D mTRE's median, mean, 90th
  percentile, the share of views under 1 mm (the SMRSR of the 3D mTRE) and over 10 mm, and the SMRSR of the mean
  projection distance;
- the fine stage's failures and warnings (``mvreg.register``'s status);
- wall time per pair: the regressor's (checkpoint load included) and the fine registration's.

``--sim-renderer diffdrr`` renders the X-rays with DiffDRR 0.6's own projector (diffdrr and torchio importable)
instead of warp_drr's, so that the X-rays and the registration's DRRs come from different code.

    python benchmarks/pipeline.py --checkpoint runs/mvreg/model.pt --preset robust --pairs 10
    python benchmarks/pipeline.py --preset global --pairs 5 --device cpu     # trains a small regressor first
    python benchmarks/pipeline.py --checkpoint M.pt --preset paper -- --iterations 200 --levels 2,1
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
if str(HERE.parent) not in sys.path:  # a fresh clone runs without `pip install -e .`
    sys.path.append(str(HERE.parent))

import _record as run_record
import torch

from mvreg.register import REGISTER_PRESETS

SCHEMA = "pipeline/1"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python benchmarks/pipeline.py",
        description="Regressor + fine registration on X-rays whose physics differ from the training DRRs: the "
        "coarse and fine 3D mTRE distributions, SMRSR, failures and wall time per pair. Options after -- go to "
        "the fine registration (mvreg.evaluate's registration options).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--checkpoint", metavar="PT", help="cross-view checkpoint (default: train a small one first)")
    p.add_argument(
        "--preset", choices=("auto", *REGISTER_PRESETS), default="auto",
        help="fine-registration preset (auto: rig for a fixed PA + LAT checkpoint, temporal otherwise)",
    )  # fmt: skip
    p.add_argument("--pairs", type=int, default=10, help="simulated pairs (2 X-rays each)")
    p.add_argument("--seed", type=int, default=2024, help="seed of the pairs, degradations and noise")
    p.add_argument(
        "--sim-intensity", choices=("mu", "diffdrr"), default="mu",
        help="what the X-rays integrate: mu (physical attenuation, Beer-Lambert) or diffdrr (the training "
        "DRRs' bone-weighted density; with --drr-intensity mu the physics still differ)",
    )  # fmt: skip
    p.add_argument("--sim-bone", type=float, default=1.5, help="bone contrast of the X-rays")
    p.add_argument(
        "--sim-renderer", choices=("warp_drr", "diffdrr"), default="warp_drr",
        help="the X-rays' projector: this project's, or DiffDRR 0.6's (diffdrr and torchio importable)",
    )  # fmt: skip
    p.add_argument("--photons", type=float, default=2.0e4, help="photons per unattenuated pixel (0: no noise)")
    p.add_argument("--blur", type=float, default=0.7, help="detector blur sigma, px (0: none)")
    p.add_argument("--gamma", default="0.8,1.25", help="gamma range LOW,HIGH ('none')")
    p.add_argument("--contrast", default="0.8,1.2", help="contrast range LOW,HIGH ('none')")
    p.add_argument("--collimation", type=float, default=0.06, help="max shutter margin per side (0: none)")
    p.add_argument("--drr-intensity", choices=("mu", "diffdrr"), default="mu", help="what the fine stage's DRRs integrate")
    p.add_argument("--bone-multiplier", type=float, default=1.0, help="bone contrast of the fine stage's DRRs")
    t = p.add_argument_group("the small training made without --checkpoint")
    t.add_argument("--train-steps", type=int, default=300, help="training steps")
    t.add_argument("--train-size", type=int, default=64, help="DRR pixels per side")
    t.add_argument("--train-phantom", type=int, default=64, help="phantom voxels per side")
    t.add_argument("--train-batch", type=int, default=4, help="samples per step")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:K")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    p.add_argument("--batch-pairs", type=int, default=0, help="pairs registered together (0: mvreg.evaluate's default for the device)")
    p.add_argument("--out", default="runs/pipeline", metavar="DIR", help="the evaluation's files and the training")
    p.add_argument("--json", metavar="PATH", help="the run record (default: OUT/pipeline.json)")
    return p


def quick_train(out: Path, *, steps: int, size: int, phantom: int, batch: int, device: str) -> Path:
    """Train a small cross-view regressor on the built-in phantom; returns its checkpoint."""
    from mvreg.train import build_parser as train_parser
    from mvreg.train import config_from_args, train

    argv = [
        "--device", device, "--out", str(out), "--steps", str(steps), "--batch-size", str(batch),
        "--image-size", str(size), "--views", "2", "--val-samples", "4",
        "--steps-per-epoch", str(max(1, min(steps, 100))), "--log-every", str(max(1, steps // 10)),
        "--set", f"data.phantom_shape={phantom},{phantom},{phantom}",
        "--set", f"optim.warmup_steps={max(1, min(40, steps // 10))}",
    ]  # fmt: skip
    train(config_from_args(train_parser().parse_args(argv)))
    ckpt = out / "model.pt"
    if not ckpt.is_file():
        raise RuntimeError(f"the training wrote no checkpoint at {ckpt}")
    return ckpt


def distribution(values: list[float]) -> dict:
    """Median, mean, 90th percentile (mm) and the shares under 1 mm and over 10 mm (%) of per-view errors."""
    v = torch.tensor([x if math.isfinite(x) else math.inf for x in values], dtype=torch.float64)
    n = len(values)
    if n == 0:
        return {"n": 0, "median": None, "mean": None, "p90": None, "under_1mm_pct": None, "over_10mm_pct": None}
    finite = v[torch.isfinite(v)]
    return {
        "n": n,
        "median": float(torch.quantile(v.clamp_max(1e30), 0.5)),  # the mean of the middle two for even n
        "mean": float(v.mean()) if len(finite) == n else math.inf,
        "p90": float(torch.quantile(v.clamp_max(1e30), 0.9)),
        "under_1mm_pct": 100.0 * float((v < 1).sum()) / n,
        "over_10mm_pct": 100.0 * float((v > 10).sum()) / n,
    }


def summarize(records: list[dict]) -> list[dict]:
    """One row per stage (coarse, fine) from ``mvreg.evaluate``'s per-view records."""
    rows = []
    for stage in ("coarse", "fine"):
        rs = [r for r in records if r["stage"] == stage and r["counted"]]
        if not rs:
            continue
        d = distribution([r["mtre_3d_mm"] for r in rs])
        mpd = [r["mrpe_mm"] for r in rs]
        pairs = {(r["ct"], r["pair"]) for r in rs}
        rows.append(
            {
                "stage": stage,
                **d,
                "smrsr_3d_pct": d["under_1mm_pct"],
                "smrsr_mpd_pct": 100.0 * sum(x < 1 for x in mpd) / len(mpd),
                "failed": sum(r["status"] == "failed" for r in rs),
                "warnings": sum(r["status"] == "warning" for r in rs),
                "pairs": len(pairs),
                "wall_per_pair_s": rs[0].get("wall_per_pair_s"),
                **(flag_counts(rs) if stage == "fine" else {}),
                **(status_counts(rs) if stage == "fine" else {}),
            }
        )
    return rows


def flag_counts(records: list[dict]) -> dict:
    """How well the low-similarity flag (views still below ``retries.below`` after the retries) tells the
    gross failures: views flagged, flagged over 10 mm and under 1 mm, and views over 10 mm left unflagged
    (all ``None`` without retries)."""
    if any(r.get("low_similarity") is None for r in records):
        keys = ("flagged", "flagged_over_10mm", "flagged_under_1mm", "over_10mm_unflagged")
        return dict.fromkeys(keys)
    flagged = [r for r in records if r["low_similarity"]]
    far = [r for r in records if not r["mtre_3d_mm"] <= 10]  # NaN counts as far
    return {
        "flagged": len(flagged),
        "flagged_over_10mm": sum(not r["mtre_3d_mm"] <= 10 for r in flagged),
        "flagged_under_1mm": sum(r["mtre_3d_mm"] < 1 for r in flagged),
        "over_10mm_unflagged": sum(not r["low_similarity"] for r in far),
    }


def status_counts(records: list[dict]) -> dict:
    """How well the fine stage's status (``ok`` / ``warning`` / ``failed``) tells the gross failures: views
    over 10 mm reported ``ok``, views under 1 mm not ``ok`` (flagged though captured), and the verification
    score's range over the views under 1 mm and over 10 mm (``None`` where a run has no such view)."""
    far = [r for r in records if not r["mtre_3d_mm"] <= 10]  # NaN counts as far
    near = [r for r in records if r["mtre_3d_mm"] < 1]
    scores = {name: [r["verification_score"] for r in rs if r.get("verification_score") is not None]
              for name, rs in (("under_1mm", near), ("over_10mm", far))}  # fmt: skip
    return {
        "over_10mm_ok": sum(r["status"] == "ok" for r in far),
        "under_1mm_flagged": sum(r["status"] != "ok" for r in near),
        "verification_under_1mm": [min(scores["under_1mm"]), max(scores["under_1mm"])] if scores["under_1mm"] else None,
        "verification_over_10mm": [min(scores["over_10mm"]), max(scores["over_10mm"])] if scores["over_10mm"] else None,
    }


def status_line(fine: dict | None) -> str:
    """The table's line on the status (:func:`status_counts`)."""
    if fine is None or "over_10mm_ok" not in fine:
        return ""

    def rng(v):
        return "-" if v is None else f"{v[0]:.3f}-{v[1]:.3f}"

    return (
        f"status: views over 10 mm reported ok: {fine['over_10mm_ok']}; views under 1 mm flagged: "
        f"{fine['under_1mm_flagged']}; verification score under 1 mm {rng(fine['verification_under_1mm'])}, "
        f"over 10 mm {rng(fine['verification_over_10mm'])}"
    )


def flag_line(fine: dict | None) -> str:
    """The table's line on the low-similarity flag (:func:`flag_counts`)."""
    if fine is None or fine.get("flagged") is None:
        return "low-similarity flag: not raised (no retries)"
    return (
        f"flagged for a low final similarity after the retries: {fine['flagged']} views "
        f"({fine['flagged_over_10mm']} over 10 mm, {fine['flagged_under_1mm']} under 1 mm); views over 10 mm "
        f"not flagged: {fine['over_10mm_unflagged']}"
    )


def _f(x, spec=".2f"):
    return "-" if x is None else format(x, spec)


def main(argv: list[str] | None = None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = []
    if "--" in argv:
        k = argv.index("--")
        argv, extra = argv[:k], argv[k + 1 :]
    args = build_parser().parse_args(argv)
    if args.pairs < 1:
        raise SystemExit("--pairs must be >= 1")
    t_start = time.perf_counter()
    from mvreg._cli import parse_device
    from mvreg.evaluate import cli as E

    device = parse_device(args.device)
    out = Path(args.out)
    trained = None
    if args.checkpoint is None:
        t0 = time.perf_counter()
        ckpt = quick_train(
            out / "train", steps=args.train_steps, size=args.train_size, phantom=args.train_phantom,
            batch=args.train_batch, device=str(device),
        )  # fmt: skip
        trained = {
            "checkpoint": str(ckpt),
            "steps": args.train_steps,
            "image_size": args.train_size,
            "phantom_shape": args.train_phantom,
            "batch_size": args.train_batch,
            "wall_s": time.perf_counter() - t0,
        }
        print(
            f"[pipeline] no --checkpoint: trained a small regressor here ({args.train_steps} steps, "
            f"{args.train_size}² DRRs of the {args.train_phantom}³ phantom, {trained['wall_s']:.0f} s): {ckpt}",
            flush=True,
        )
    else:
        ckpt = Path(args.checkpoint)
    ev_argv = [
        "--cross", str(ckpt), "--pairs", str(args.pairs), "--seed", str(args.seed),
        "--sim-intensity", args.sim_intensity, "--sim-bone", str(args.sim_bone),
        "--sim-renderer", args.sim_renderer, "--photons", str(args.photons),
        "--blur", str(args.blur), "--gamma", args.gamma, "--contrast", args.contrast,
        "--collimation", str(args.collimation), "--intensity", args.drr_intensity,
        "--bone-multiplier", str(args.bone_multiplier), "--preset", args.preset,
        "--device", str(device), "--threads", str(args.threads), "--batch-pairs", str(args.batch_pairs),
        "--out", str(out / "evaluate"), "--progress", "off", *extra,
    ]  # fmt: skip
    ev_args = E.build_parser().parse_args(ev_argv)
    ev_args.argv = ev_argv  # recorded as the evaluation's command
    try:
        doc = E.run(ev_args)
    except (FileNotFoundError, ValueError, ImportError) as exc:  # bad input (a refused checkpoint): one line
        print(f"pipeline: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    args.preset = doc["register_preset"]  # auto resolved by the checkpoint's views
    rows = summarize(doc["views"])
    headers = ["stage", "views", "median mm", "mean mm", "p90 mm", "< 1 mm", "> 10 mm", "SMRSR proj.",
               "failed", "warnings", "s / pair"]  # fmt: skip
    body = [
        [
            r["stage"], str(r["n"]), _f(r["median"]), _f(r["mean"]), _f(r["p90"]), f"{r['under_1mm_pct']:.0f} %",
            f"{r['over_10mm_pct']:.0f} %", f"{r['smrsr_mpd_pct']:.0f} %",
            str(r["failed"]) if r["stage"] == "fine" else "-", str(r["warnings"]) if r["stage"] == "fine" else "-",
            _f(r["wall_per_pair_s"], ".3g"),
        ]
        for r in rows
    ]  # fmt: skip
    fine = next((r for r in rows if r["stage"] == "fine"), None)
    coarse = next((r for r in rows if r["stage"] == "coarse"), None)
    total = None
    if fine and coarse and fine["wall_per_pair_s"] is not None and coarse["wall_per_pair_s"] is not None:
        total = fine["wall_per_pair_s"] + coarse["wall_per_pair_s"]
    setting = doc["registration_by_method"].get("cross-view", "")
    table = (
        f"pipeline: {doc['cts']['CT1']} | {args.pairs} pairs | X-rays {'μ' if args.sim_intensity == 'mu' else 'density'}, bone {args.sim_bone:g}, "
        f"{args.photons:g} photons, blur {args.blur:g} px, gamma {args.gamma}, contrast {args.contrast}, "
        f"shutters ≤ {args.collimation:g} | DRRs {args.drr_intensity}, bone {args.bone_multiplier:g}\n"
        f"fine registration (preset {args.preset}{' ' + ' '.join(extra) if extra else ''}): {setting}\n"
        + run_record.format_table(headers, body)
        + f"\n{flag_line(fine)}"
        + f"\n{status_line(fine)}"
        + f"\nwall per pair, regressor + refinement: {_f(total, '.3g')} s ({doc['machine']['device_name']}, "
        f"{doc['machine']['torch_threads']} torch threads)\nX-rays rendered by {args.sim_renderer}"
        + (f"\nregressor: trained here ({trained['steps']} steps, {trained['wall_s']:.0f} s)" if trained else "")
    )
    print(table)
    path = Path(args.json) if args.json else out / "pipeline.json"
    args.extra, args.trained = extra, trained
    if trained is None:  # a given checkpoint: the small training's options did not apply
        for name in ("train_steps", "train_size", "train_phantom", "train_batch"):
            setattr(args, name, None)
    run_record.write_run_record(
        path,
        schema=SCHEMA,
        t_start=t_start,
        device=device,
        machine=run_record.machine_info(),
        gpu=run_record.gpu_info(device),
        args=args,
        rows=rows,
        table=table,
    )
    print(f"[pipeline] wrote {path}")
    return {
        "rows": rows,
        "wall_per_pair_s": total,
        "trained": trained,
        "registration": setting,
        "sim_renderer": args.sim_renderer,
        "evaluation": str(out / "evaluate" / "results.json"),
    }


if __name__ == "__main__":
    main()
