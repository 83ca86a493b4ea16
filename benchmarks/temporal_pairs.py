"""Temporal pairs from a trained regressor: which registration settings capture every view, and does the status
say so when one is not captured.

The paper's own setting (§3B): two X-ray frames near one view of one patient, no known relation between them.
For each variant (a named registration setting, :data:`VARIANTS`, or one given by ``--variant NAME=ARGS``) this
runs ``benchmarks/pipeline.py`` — the same ``--pairs`` pairs of the same seed, X-rays of another physics than
the DRRs' — as its own child process, then compares them:

- coarse (the regressor's estimates) and fine: the 3D mTRE's median, mean, 90th percentile, shares under 1 mm
  and over 10 mm;
- how well the status tells the failures: views over 10 mm reported ``ok``, views under 1 mm flagged (status not
  ``ok``), and for each verification threshold what a check at it would have missed and falsely raised;
- wall time per pair of the fine stage.

Every variant's row is written as it ends (``DIR/temporal_pairs.json``, ``DIR/summary.md``, and the per-view
``DIR/views.jsonl``), so a run cut off keeps what it finished; ``--budget-s`` stops starting variants that
cannot finish and cuts the one running at the deadline.

    python benchmarks/temporal_pairs.py --checkpoint model.pt --volume cxr.nii --pairs 50 --device cuda
    python benchmarks/temporal_pairs.py --checkpoint model.pt --volume cxr.nii --pairs 10 --device cpu \\
        --threads 2 --variants default,temporal -- --work-size 128
    python benchmarks/temporal_pairs.py ... --variant 'partner2=--preset temporal --set partner.rounds=2'

Options after ``--`` go to every variant's registration (``mvreg.evaluate``'s registration options).
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
if str(HERE.parent) not in sys.path:  # a fresh clone runs without `pip install -e .`
    sys.path.append(str(HERE.parent))

import _record as run_record
from pipeline import distribution, status_counts

from mvreg.files.atomic import write_json_atomic, write_text_atomic
from mvreg.metrics import IN_FIELD_COVERAGE, in_field

SCHEMA = "temporal_pairs/1"
_VERIFY = ["--set", "checks.verify_below=0.9", "--set", "checks.max_move_mm=0"]
#: Named variants: the registration options each adds (``default``: none, the users' ``--preset auto``).
VARIANTS: dict[str, list[str]] = {
    "default": [],
    "paper": ["--preset", "paper"],
    "paper+verify": ["--preset", "paper", *_VERIFY],
    "paper+partner": ["--preset", "paper", *_VERIFY, "--set", "partner.rounds=1"],
    "global": ["--preset", "global"],
    "global+verify": ["--preset", "global", *_VERIFY],
    "temporal": ["--preset", "temporal"],
    "robust": ["--preset", "robust"],
}
DEFAULT_VARIANTS = "default,paper,global,global+verify,temporal"
THRESHOLDS = (0.6, 0.65, 0.7, 0.75, 0.8, 0.82, 0.85, 0.88, 0.9, 0.92, 0.94, 0.96)
PHYSICS = ("sim_intensity", "sim_renderer", "sim_bone", "photons", "blur", "gamma", "contrast", "collimation", "drr_intensity", "bone_multiplier")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python benchmarks/temporal_pairs.py",
        description="Registration variants on the same temporal pairs of a trained regressor's CT: coarse and "
        "fine 3D mTRE distributions, how well the status tells the views over 10 mm, wall per pair. Options "
        "after -- go to every variant's registration.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--checkpoint", required=True, metavar="PT", help="cross-view checkpoint (mvreg.train)")
    p.add_argument("--volume", metavar="CT", help="the checkpoint's CT where it moved (mvreg.evaluate --volume)")
    p.add_argument("--pairs", type=int, default=50, help="temporal pairs (2 X-rays each), the same for every variant")
    p.add_argument("--seed", type=int, default=2026, help="seed of the pairs, degradations and noise")
    p.add_argument(
        "--variants", default=DEFAULT_VARIANTS,
        help=f"comma list of the named variants to run, in order (known: {', '.join(VARIANTS)})",
    )  # fmt: skip
    p.add_argument(
        "--variant", action="append", default=[], metavar="NAME=ARGS",
        help="a further variant: a name and the registration options it adds, e.g. "
        "'partner2=--preset temporal --set partner.rounds=2' (repeatable; run after --variants)",
    )  # fmt: skip
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:K")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    p.add_argument("--batch-pairs", type=int, default=0, help="pairs registered together (0: mvreg.evaluate's default for the device)")
    p.add_argument("--budget-s", type=float, default=0.0, help="wall budget for all variants (0: none)")
    p.add_argument("--out", default="runs/temporal_pairs", metavar="DIR", help="results and each variant's run")
    g = p.add_argument_group("X-ray physics (benchmarks/pipeline.py's options; defaults: its own)")
    g.add_argument("--sim-intensity", choices=("mu", "diffdrr"), help="what the X-rays integrate")
    g.add_argument("--sim-bone", type=float, help="bone contrast of the X-rays")
    g.add_argument("--sim-renderer", choices=("warp_drr", "diffdrr"), help="the X-rays' projector (DiffDRR's: diffdrr importable)")
    g.add_argument("--photons", type=float, help="photons per unattenuated pixel (0: no noise)")
    g.add_argument("--blur", type=float, help="detector blur sigma, px")
    g.add_argument("--gamma", help="gamma range LOW,HIGH ('none')")
    g.add_argument("--contrast", help="contrast range LOW,HIGH ('none')")
    g.add_argument("--collimation", type=float, help="max shutter margin per side")
    g.add_argument("--drr-intensity", choices=("mu", "diffdrr"), help="what the fine stage's DRRs integrate")
    g.add_argument("--bone-multiplier", type=float, help="bone contrast of the fine stage's DRRs")
    return p


def parse_variants(names: str, extra: list[str]) -> list[tuple[str, list[str]]]:
    """``[(name, registration options)]`` from ``--variants`` and ``--variant NAME=ARGS``."""
    out = []
    for name in [n.strip() for n in names.split(",") if n.strip()]:
        if name not in VARIANTS:
            raise SystemExit(f"temporal_pairs: unknown variant {name!r}; known: {', '.join(VARIANTS)}")
        out.append((name, list(VARIANTS[name])))
    for spec in extra:
        name, sep, rest = spec.partition("=")
        if not sep or not name.strip():
            raise SystemExit(f"temporal_pairs: --variant wants NAME=ARGS, got {spec!r}")
        out.append((name.strip(), shlex.split(rest)))
    names_seen = [n for n, _ in out]
    dup = {n for n in names_seen if names_seen.count(n) > 1}
    if dup:
        raise SystemExit(f"temporal_pairs: variant names must differ, repeated: {', '.join(sorted(dup))}")
    return out


def pipeline_command(args, name: str, options: list[str], extra: list[str], out: Path) -> list[str]:
    """The child command of one variant: ``benchmarks/pipeline.py`` on the shared pairs."""
    preset = ["--preset", options[options.index("--preset") + 1]] if "--preset" in options else []
    rest = [o for i, o in enumerate(options) if not (o == "--preset" or (i and options[i - 1] == "--preset"))]
    cmd = [sys.executable, str(HERE / "pipeline.py"), "--checkpoint", args.checkpoint, "--pairs", str(args.pairs),
           "--seed", str(args.seed), "--device", args.device, "--threads", str(args.threads),
           "--batch-pairs", str(args.batch_pairs), "--out", str(out / name), *preset]  # fmt: skip
    for key in PHYSICS:
        value = getattr(args, key)
        if value is not None:
            cmd += [f"--{key.replace('_', '-')}", str(value)]
    reg = (["--volume", args.volume] if args.volume else []) + rest + extra
    return cmd + (["--", *reg] if reg else [])


def threshold_sweep(fine: list[dict], thresholds=THRESHOLDS) -> list[dict]:
    """For each verification threshold: the views over 10 mm it would pass (missed) and the views under 1 mm
    it would flag (false alarms), from the recorded verification scores."""
    far = [r for r in fine if not r["mtre_3d_mm"] <= 10]  # NaN counts as far
    near = [r for r in fine if r["mtre_3d_mm"] < 1]
    def score(r):  # a view without a score (a failed one) passes no threshold
        v = r.get("verification_score")
        return -math.inf if v is None or not math.isfinite(v) else v

    rows = []
    for t in thresholds:
        rows.append({
            "threshold": t,
            "over_10mm_passed": sum(score(r) >= t for r in far),
            "under_1mm_flagged": sum(score(r) < t for r in near),
            "over_10mm": len(far),
            "under_1mm": len(near),
        })  # fmt: skip
    return rows


def variant_row(name: str, options: list[str], records: list[dict], wall_s: float, measure: str = "mncc") -> dict:
    """One variant's row from ``mvreg.evaluate``'s per-view records: every view, then the views in the field
    (:func:`mvreg.metrics.in_field`) apart, and how many of the others the status flagged; ``measure``: the
    verification's (``checks.verify_measure``), whose scores the threshold sweep reads."""
    coarse = [r for r in records if r["stage"] == "coarse" and r["counted"]]
    fine = [r for r in records if r["stage"] == "fine" and r["counted"]]
    told = status_counts(fine)  # views over 10 mm reported ok, views under 1 mm flagged
    inside = [r for r in fine if in_field(r)]
    outside = [r for r in fine if not in_field(r)]
    told_in = status_counts(inside) if inside else {"over_10mm_ok": 0, "under_1mm_flagged": 0}
    return {
        "variant": name,
        "options": options,
        "views": len(fine),
        "pairs": len({r["pair"] for r in fine}),
        "coarse": distribution([r["mtre_3d_mm"] for r in coarse]),
        "fine": distribution([r["mtre_3d_mm"] for r in fine]),
        "flagged": sum(r["status"] != "ok" for r in fine),
        "over_10mm_ok": told["over_10mm_ok"],
        "under_1mm_flagged": told["under_1mm_flagged"],
        "wall_per_pair_s": fine[0]["wall_per_pair_s"] if fine else None,
        "stage_wall_per_pair_s": fine[0].get("stage_wall_per_pair_s") if fine else None,
        "command_wall_s": wall_s,
        "verify_measure": measure,
        "sweep": threshold_sweep(fine),
        "in_field": {
            "views": len(inside),
            "fine": distribution([r["mtre_3d_mm"] for r in inside]),
            "flagged": sum(r["status"] != "ok" for r in inside),
            "over_10mm_ok": told_in["over_10mm_ok"],
            "under_1mm_flagged": told_in["under_1mm_flagged"],
            "sweep": threshold_sweep(inside),
        },
        "out_of_field": {"views": len(outside), "flagged": sum(r["status"] != "ok" for r in outside)},
    }


def _f(x, spec=".2f"):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def format_tables(rows: list[dict], skipped: list[dict]) -> str:
    headers = ["variant", "views", "coarse median", "fine median", "mean", "p90", "< 1 mm", "> 10 mm", "flagged",
               "> 10 mm ok", "< 1 mm flagged", "s / pair"]  # fmt: skip
    body = [
        [r["variant"], str(r["views"]), _f(r["coarse"]["median"]), _f(r["fine"]["median"]), _f(r["fine"]["mean"]),
         _f(r["fine"]["p90"]), f"{r['fine']['under_1mm_pct']:.0f} %", f"{r['fine']['over_10mm_pct']:.0f} %",
         str(r["flagged"]), str(r["over_10mm_ok"]), str(r["under_1mm_flagged"]), _f(r["wall_per_pair_s"], ".3g")]
        for r in rows
    ]  # fmt: skip
    body += [[s["variant"], "-", "-", "-", "-", "-", "-", "-", "-", "-", "-", s["status"]] for s in skipped]
    text = run_record.format_table(headers, body)
    if rows and any("in_field" in r for r in rows):
        heads = ["variant", "views in the field", "fine median", "< 1 mm", "> 10 mm", "> 10 mm ok", "< 1 mm flagged",
                 "out of the field", "of them flagged"]  # fmt: skip
        part = []
        for r in rows:
            f, o = r["in_field"], r["out_of_field"]
            part.append([r["variant"], str(f["views"]), _f(f["fine"]["median"]),
                         "-" if not f["views"] else f"{f['fine']['under_1mm_pct']:.0f} %",
                         "-" if not f["views"] else f"{f['fine']['over_10mm_pct']:.0f} %",
                         str(f["over_10mm_ok"]), str(f["under_1mm_flagged"]), str(o["views"]), str(o["flagged"])])  # fmt: skip
        text += (f"\n\nviews in the field (the body on >= {IN_FIELD_COVERAGE:g} of the detector at the true pose) "
                 "and the others\n")
        text += run_record.format_table(heads, part)
    if rows:
        heads = ["verification threshold"] + [f"{r['variant']} ({r.get('verify_measure', 'mncc')})" for r in rows]
        sweep = [
            [f"{t:g}"] + [f"{r['sweep'][k]['over_10mm_passed']}/{r['sweep'][k]['over_10mm']} missed, "
                          f"{r['sweep'][k]['under_1mm_flagged']}/{r['sweep'][k]['under_1mm']} false"
                          for r in rows]
            for k, t in enumerate(THRESHOLDS)
        ]  # fmt: skip
        text += ("\n\nverification score (each variant's measure at the final pose): views over 10 mm passed / "
                 "views under 1 mm flagged\n")
        text += run_record.format_table(heads, sweep)
    timed = [r for r in rows if r.get("stage_wall_per_pair_s")]
    if timed:
        names = list(dict.fromkeys(k for r in timed for k in r["stage_wall_per_pair_s"]))
        heads = ["variant"] + names
        body = [[r["variant"]] + [_f(r["stage_wall_per_pair_s"].get(k), ".3g") for k in names] for r in timed]
        text += "\n\nwall per pair by stage (s; the registration's setup, its stages in order, its checks)\n"
        text += run_record.format_table(heads, body)
    return text


def _views(name: str, records: list[dict]) -> list[dict]:
    keep = ("pair", "view", "stage", "mtre_3d_mm", "status", "reason", "similarity", "verification_score",
            "body_coverage", "structure")
    return [{"variant": name, **{k: r.get(k) for k in keep}} for r in records if r["counted"]]


def main(argv: list[str] | None = None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = []
    if "--" in argv:
        k = argv.index("--")
        argv, extra = argv[:k], argv[k + 1 :]
    args = build_parser().parse_args(argv)
    if args.pairs < 1:
        raise SystemExit("temporal_pairs: --pairs must be >= 1")
    if not Path(args.checkpoint).is_file():
        raise SystemExit(f"temporal_pairs: no checkpoint at {args.checkpoint}")
    variants = parse_variants(args.variants, args.variant)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    deadline = t_start + args.budget_s if args.budget_s > 0 else math.inf
    rows, skipped, views, last_wall = [], [], [], 0.0
    command = "python benchmarks/temporal_pairs.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    for name, options in variants:
        left = deadline - time.perf_counter()
        if left < max(30.0, 0.8 * last_wall):  # the last variant's wall, a guide to whether this one fits
            skipped.append({"variant": name, "options": options, "status": "not run (budget)"})
            continue
        cmd = pipeline_command(args, name, options, extra, out)
        print(f"[temporal_pairs] {name}: {' '.join(shlex.quote(c) for c in cmd)}", flush=True)
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, timeout=None if math.isinf(left) else left)
            status = "ok" if proc.returncode == 0 else f"exit {proc.returncode}"
        except subprocess.TimeoutExpired:
            status = "cut off (budget)"
        last_wall = time.perf_counter() - t0
        result = out / name / "evaluate" / "results.json"
        if status != "ok" or not result.is_file():
            skipped.append({"variant": name, "options": options, "status": status})
        else:
            evaluated = json.loads(result.read_text())
            records, measure = evaluated["views"], evaluated["register"]["checks"]["verify_measure"]
            rows.append(variant_row(name, options, records, last_wall, measure))
            views += _views(name, records)
        table = format_tables(rows, skipped)
        doc = {"schema": SCHEMA, "command": command, "pairs": args.pairs, "seed": args.seed,
               "extra": extra, "rows": rows, "skipped": skipped, "machine": run_record.machine_info(),
               "git": run_record.git_info(),
               "wall_s": time.perf_counter() - t_start}  # fmt: skip
        write_json_atomic(out / "temporal_pairs.json", doc)
        write_text_atomic(out / "views.jsonl", "".join(json.dumps(v) + "\n" for v in views))
        write_text_atomic(out / "summary.md", f"`{command}`\n\n```\n{table}\n```\n")
    table = format_tables(rows, skipped)
    print(table)
    print(f"[temporal_pairs] wrote {out / 'temporal_pairs.json'}, summary.md and views.jsonl")
    return {"rows": rows, "skipped": skipped}


if __name__ == "__main__":
    main()
