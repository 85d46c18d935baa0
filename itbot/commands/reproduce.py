"""`itbot reproduce [--out DIR] [--duration S]`: the paper's Table 3 side by side with ours."""

from __future__ import annotations

import argparse
import math

# Paper Table 3 (rad): scenario -> (MAE j1, MAE j2, SDE j1, SDE j2).
PAPER_TABLE3 = {
    "paper-s1": (0.0032, 0.0010, 0.0136, 0.0015),
    "paper-s2": (0.0789, 0.1055, 0.0345, 0.0545),
    "paper-s3": (0.0561, 0.0559, 0.0254, 0.0298),
}
ROWS = ("paper-s1", "paper-s2", "paper-s3", "paper-s3-literal")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="reproduce the paper's Table 3 and Figs 6-8")
    p.add_argument("--out", default="out/reproduce", metavar="DIR", help="where table.md and PNGs go")
    p.add_argument("--duration", type=float, default=20.0, metavar="S", help="horizon per run (s)")
    p.set_defaults(handler=run)


def table(results: dict) -> str:
    """Markdown: one row per (scenario, source), MAE and SDE per joint in the paper's unit and what
    the RT cycle latched (a fault stops the run, so its MAE covers the stop and the hold), plus the
    S2/S3 ratio (dimensionless)."""
    from hmi.units import JOINTS, TABLE3_UNIT

    columns = [f"{stat} {joint} ({TABLE3_UNIT})" for stat in ("MAE", "SDE") for joint in JOINTS]
    lines = [f"| scenario | source | {' | '.join(columns)} | RT cycle fault |", "|---" * 7 + "|"]
    for name in ROWS:
        if name in PAPER_TABLE3:
            a, b, c, d = PAPER_TABLE3[name]
            lines.append(f"| {name} | paper (Simulink) | {a:.4f} | {b:.4f} | {c:.4f} | {d:.4f} | |")
        for fidelity in ("ideal", "full"):
            m = results[name, fidelity]
            (a, b), (c, d) = m["mae_rad"], m["sde_rad"]
            fault = m["faults"][0] if m["faults"] else "none"
            lines.append(f"| {name} | ours, {fidelity} | {a:.5f} | {b:.5f} | {c:.5f} | {d:.5f} | {fault} |")
    lines += ["", f"| MAE ratio S2 / S3 (-) | {' | '.join(JOINTS)} |", "|---|---|---|"]
    p2, p3 = PAPER_TABLE3["paper-s2"], PAPER_TABLE3["paper-s3"]
    lines.append(f"| paper | {p2[0] / p3[0]:.1f} | {p2[1] / p3[1]:.1f} |")
    for fidelity in ("ideal", "full"):
        s2, s3 = results["paper-s2", fidelity]["mae_rad"], results["paper-s3", fidelity]["mae_rad"]
        lines.append(f"| ours, {fidelity} | {s2[0] / s3[0]:.0f} | {s2[1] / s3[1]:.0f} |")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    from itbot.cli import CliError

    if not (math.isfinite(args.duration) and 0 < args.duration <= 600):
        raise CliError(f"--duration {args.duration}: must be a finite number of seconds in (0, 600]")
    import sys
    from pathlib import Path

    from hmi.plots import plot_joint_tracking
    from itbot.scenarios import run_scenario
    from itbot.sim import LOG_Q, LOG_QREF, LOG_TAU

    out = Path(args.out)
    results = {}
    for i, name in enumerate(ROWS):
        for fidelity in ("ideal", "full"):
            print(f"[{2 * i + (fidelity == 'full') + 1}/{2 * len(ROWS)}] {name} {fidelity} ...",
                  file=sys.stderr, flush=True)
            r, _ = run_scenario(name, fidelity, args.duration, quiet=(i > 0))
            results[name, fidelity] = r.metrics()
            plot_joint_tracking(out / f"{name}-{fidelity}.png", r.t, r.col(LOG_Q), r.col(LOG_QREF),
                                r.col(LOG_TAU), f"{name} ({fidelity} fidelity, {r.controller})")
    text = table(results)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(text)
    print(text)
    print(f"wrote {out / 'table.md'} and {2 * len(ROWS)} figures in {out}", file=sys.stderr)
    return 0
