"""How well each verification measure tells captured views from failed ones, from an evaluation's final poses.

``mvreg.evaluate`` records every view's final pose (``T_world_from_cam``) and its 3D mTRE. For the evaluation's
first CT and method (simulated X-rays; DeepFluoro's real ones are not re-created), this re-creates its X-rays (the same command, the same seed: simulated X-rays are a function of the seed) and scores
every view once more at its final pose by each measure of ``--measures`` — the verification of
:mod:`mvreg.register.verify` (the registration's similarity settings, fitted bone contrast and working size,
with that measure) — then reports, over all views and over the views in the field (the body on at least
:data:`mvreg.metrics.IN_FIELD_COVERAGE` of the detector at the true pose):

- the lowest score of a captured view (under 1 mm) and the highest of a view over 10 mm;
- for each threshold, the views over 10 mm it passes and the captured views it flags;
- for the recorded measure, the largest difference from the recorded ``verification_score`` (a check that the
  poses and X-rays are those of the run).

    python benchmarks/verification_scores.py --results runs/tp/default/evaluate/results.json \\
        --checkpoint chest-cross-view.pt --volume cxr.nii --device cpu

``--checkpoint`` / ``--volume`` name the files where they are on this machine (the recorded command's paths may
be another machine's). Writes ``--json`` (default: beside the results, ``verification_scores.json``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shlex
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
if str(HERE.parent) not in sys.path:  # a fresh clone runs without `pip install -e .`
    sys.path.append(str(HERE.parent))

import torch

import _record as run_record

from mvreg.files.atomic import write_json_atomic
from mvreg.metrics import IN_FIELD_COVERAGE, in_field

SCHEMA = "verification_scores/1"
MEASURES = ("mncc", "mncc_fg", "gc", "ncc")
THRESHOLDS = (0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.82, 0.85, 0.9)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python benchmarks/verification_scores.py",
        description="Score an evaluation's final poses by each verification measure; how well each tells the "
        "captured views (under 1 mm) from the views over 10 mm.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--results", required=True, metavar="JSON", help="mvreg.evaluate's results.json")
    p.add_argument("--checkpoint", metavar="PT", help="the evaluation's checkpoint, where it is on this machine")
    p.add_argument("--volume", metavar="CT", help="the checkpoint's CT, where it is on this machine")
    p.add_argument("--measures", default=",".join(MEASURES), help="comma list of verification measures")
    p.add_argument("--sizes", default="0", help="comma list of verification sizes (checks.verify_size; 0: the working size)")
    p.add_argument("--device", default="cpu", help="auto, cpu, cuda or cuda:K")
    p.add_argument("--json", metavar="PATH", help="the record (default: verification_scores.json beside --results)")
    return p


def evaluation_args(command: str, checkpoint: str | None, volume: str | None) -> argparse.Namespace:
    """The recorded ``mvreg.evaluate`` command's arguments, with this machine's checkpoint and CT paths."""
    from mvreg.evaluate.cli import build_parser as evaluate_parser

    argv = shlex.split(command)
    argv = argv[argv.index("mvreg.evaluate") + 1 :] if "mvreg.evaluate" in argv else argv[1:]
    argv = [a for a in argv if a != "--"]
    args = evaluate_parser().parse_args(argv)
    if checkpoint:
        for key in ("cross", "single", "diffpose"):
            if getattr(args, key):
                setattr(args, key, [checkpoint])
    if volume:
        args.volume = [volume]
    return args


def separation(scores: list[float], errors: list[float], thresholds=THRESHOLDS) -> dict:
    """The captured views' lowest score, the far views' highest, and each threshold's misses and false alarms."""
    near = [s for s, e in zip(scores, errors) if e < 1]
    far = [s for s, e in zip(scores, errors) if not e <= 10]
    return {
        "under_1mm": len(near),
        "over_10mm": len(far),
        "under_1mm_lowest": min(near) if near else None,
        "over_10mm_highest": max(far) if far else None,
        "sweep": [{"threshold": t, "over_10mm_passed": sum(s >= t for s in far),
                   "under_1mm_flagged": sum(s < t for s in near)} for t in thresholds],  # fmt: skip
    }


def score_views(doc: dict, args: argparse.Namespace, measures: list[str], sizes: list[int], device):
    """Every fine view of the evaluation's first method, scored at its final pose by each measure at each
    verification size; returns the rows (a score per ``measure@size``) and what was scored."""
    from mvreg.evaluate.cases import registration_defaults, working_case
    from mvreg.evaluate.cli import _cases
    from mvreg.register import Checks, RegistrationProblem, registration_bone, registration_volume
    from mvreg.register.options import register_config_from_args
    from mvreg.register.verify import Verifier

    if args.deepfluoro:
        raise SystemExit("verification_scores: re-creates simulated X-rays only, not DeepFluoro's")
    registration_defaults(args)
    case = _cases(args, device)[0]
    cfg = register_config_from_args(args, fixed=case.fixed)
    case = working_case(case, doc.get("work_size"))
    method = next(r["method"] for r in doc["views"] if r["stage"] == "fine")
    fine = [r for r in doc["views"] if r["stage"] == "fine" and r["method"] == method and r["ct"] == "CT1"]
    P = case.T_true.shape[0]
    T = torch.zeros(P, 2, 4, 4, dtype=torch.float64)
    for r in fine:
        T[r["pair"], r["view"]] = torch.tensor(r["T_world_from_cam"], dtype=torch.float64)
    sim = cfg.local.similarity
    volume = registration_volume(case.scene, cfg)
    bone = registration_bone(case.scene) if sim.fit_bone else None
    problem = RegistrationProblem(volume, case.scene.affine, case.detector, case.images.to(volume.device),
                                  case.scene.drr.method, bone)  # fmt: skip
    scores = {}
    for size in sizes:
        for m in measures:
            checks = dataclasses.replace(cfg.checks, verify_measure=m, verify_size=size)
            scores[label(m, size)] = Verifier(problem, sim, checks)(T)
    rows = []
    for r in fine:
        p, i = r["pair"], r["view"]
        rows.append({"pair": p, "view": i, "mtre_3d_mm": r["mtre_3d_mm"], "status": r["status"],
                     "body_coverage": r.get("body_coverage"), "recorded": r.get("verification_score"),
                     **{k: float(v[p, i]) for k, v in scores.items()}})  # fmt: skip
    recorded = label(cfg.checks.verify_measure, cfg.checks.verify_size)
    return rows, {"method": method, "recorded_measure": recorded, "work_size": doc.get("work_size"),
                  "scored": list(scores)}  # fmt: skip


def label(measure: str, size: int) -> str:
    """A score's name: the measure, and ``@size`` where it is not the working size's."""
    return measure if not size else f"{measure}@{size}"


def _f(x):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.3f}"


def main(argv: list[str] | None = None) -> dict:
    from mvreg._cli import parse_device

    args = build_parser().parse_args(argv)
    path = Path(args.results)
    if not path.is_file():
        raise SystemExit(f"verification_scores: no results file at {path}")
    doc = json.loads(path.read_text())
    if not any("T_world_from_cam" in r for r in doc.get("views", [])):
        raise SystemExit(f"verification_scores: {path} records no final poses (T_world_from_cam)")
    measures = [m.strip() for m in args.measures.split(",") if m.strip()]
    sizes = [int(x) for x in args.sizes.split(",") if x.strip()]
    ev = evaluation_args(doc["command"], args.checkpoint, args.volume)
    ev.device = args.device
    rows, info = score_views(doc, ev, measures, sizes, parse_device(args.device))
    rec = info["recorded_measure"]
    diffs = [abs(r[rec] - r["recorded"]) for r in rows if rec in r and r["recorded"] is not None]
    subsets = {"all views": rows, "views in the field": [r for r in rows if in_field(r)]}
    result = {m: {name: separation([r[m] for r in rs], [r["mtre_3d_mm"] for r in rs]) for name, rs in subsets.items()}
              for m in info["scored"]}  # fmt: skip
    headers = ["measure", "views", "captured lowest", "over 10 mm highest"] + [f"{t:g}" for t in THRESHOLDS]
    body = []
    for m in info["scored"]:
        for name, sep in result[m].items():
            body.append([m, f"{name} ({sep['under_1mm']} < 1 mm, {sep['over_10mm']} > 10 mm)",
                         _f(sep["under_1mm_lowest"]), _f(sep["over_10mm_highest"])]
                        + [f"{s['over_10mm_passed']}/{s['under_1mm_flagged']}" for s in sep["sweep"]])  # fmt: skip
    table = run_record.format_table(headers, body)
    print(f"verification at each view's final pose ({info['method']}, working size {info['work_size']}); per "
          f"threshold: views over 10 mm passed / captured views flagged")
    print(table)
    if diffs:
        print(f"the recorded measure ({rec}) reproduced within {max(diffs):.2e} of the run's scores")
    out = {"schema": SCHEMA, "results": str(path), "measures": measures, "sizes": sizes, "separation": result, "views": rows,
           "recorded_measure_max_diff": max(diffs) if diffs else None, **info,
           "machine": run_record.machine_info(), "git": run_record.git_info()}  # fmt: skip
    target = Path(args.json) if args.json else path.parent / "verification_scores.json"
    write_json_atomic(target, out)
    print(f"[verification_scores] wrote {target}")
    return out


if __name__ == "__main__":
    main()
