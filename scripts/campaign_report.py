"""The campaign's report: the summary figures, the plots, report.md and report.json, and
the lines printed (the JSON summary last)."""

from __future__ import annotations

import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from campaign_draw import FAULT_KINDS
from campaign_judge import POSE_TOL_M, U_TOL, V_TOL


def percentile(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 3) if values else None


def summarise(results: list[dict[str, Any]], wall_s: float, jobs: int) -> dict[str, Any]:
    within = [r for r in results if not r["above_w_bar"]]
    above = [r for r in results if r["above_w_bar"]]
    conv = [r["t_converge_s"] for r in within if r.get("t_converge_s") is not None]
    pose = [r["final_pose_error_m"] for r in within if r.get("final_pose_error_m") is not None]
    faults = [f for r in results for f in r.get("faults", [])]
    by_kind = {
        k: {
            "injected": sum(f["kind"] == k for f in faults),
            "handled": sum(f["kind"] == k and f["handled"] for f in faults),
        }
        for k in FAULT_KINDS
    }
    crossed: dict[str, int] = {}
    for r in within:
        for name in r.get("crossed", []):
            crossed[name] = crossed.get(name, 0) + 1
    flight_walls = [r["wall_s"] for r in results]
    return {
        "flights": len(results),
        "within_w_bar": len(within),
        "passed": sum(r["passed"] for r in within),
        "converged": sum(r["outcome"] == "converged" for r in within),
        "lost_to_fault": sum(r["outcome"] == "lost_to_fault" for r in within),
        "violations": sum(bool(r.get("violation")) for r in within),
        "hangs": sum(bool(r.get("hung")) for r in results),
        "errors": sum(r["outcome"] == "error" for r in results),
        "t_converge_s_median": percentile(conv, 50),
        "t_converge_s_p95": percentile(conv, 95),
        "pose_error_m_p95": percentile(pose, 95),
        "wind_flights": sum(_wind(r) is not None for r in results),
        "above_w_bar": len(above),
        "above_w_bar_passed": sum(r["passed"] for r in above),
        "above_w_bar_violations": sum(bool(r.get("violation")) for r in above),
        "faults": by_kind,
        "crossed_within_w_bar": crossed,
        "wall_s": round(wall_s, 1),
        "jobs": jobs,
        "wall_s_per_flight": round(statistics.fmean(flight_walls), 2) if results else None,
        "campaign_wall_s_per_flight": round(wall_s / len(results), 2) if results else None,
    }


def _wind(result: dict[str, Any]) -> float | None:
    """The steady wind's push (m/s^2) a flight was drawn with, None when it flew calm."""
    draw = result.get("draw") or {}
    return draw.get("wind_accel_m_s2") if draw.get("wind") else None


def write_plots(results: list[dict[str, Any]], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names: list[str] = []

    def save(fig: Any, ax: Any, title: str, name: str) -> None:
        ax.set_title(title)
        fig.tight_layout()
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        names.append(name)

    conv = [r["t_converge_s"] for r in results if r.get("t_converge_s") is not None]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.hist(conv, bins=max(5, min(30, len(conv) // 2 or 1)), color="tab:blue")
    ax.set_xlabel("time to converge from servo start (s, sim)")
    ax.set_ylabel("flights")
    save(fig, ax, "Convergence times", "convergence_hist.png")

    colours = {
        "converged": "tab:green",
        "handled": "tab:blue",
        "lost_to_fault": "tab:cyan",
        "not_converged": "tab:orange",
        "fault_unhandled": "tab:purple",
        "violation": "tab:red",
        "hung": "black",
        "error": "grey",
    }
    fig, ax = plt.subplots(figsize=(6, 5))
    for outcome, colour in colours.items():
        pts = [r["draw"]["position_m"] for r in results if r["outcome"] == outcome]
        for marker, above in (("o", False), ("x", True)):
            sel = [
                p
                for p, r in zip(pts, [r for r in results if r["outcome"] == outcome], strict=True)
                if r["above_w_bar"] == above
            ]
            if sel:
                label = f"{outcome}{' (above w_bar)' if above else ''}"
                ax.scatter([p[1] for p in sel], [p[0] for p in sel], c=colour, marker=marker,
                           label=label)  # fmt: skip
    ax.scatter([0], [0], marker="*", c="gold", s=150, label="target centroid")
    ax.set_xlabel("initial east (m)")
    ax.set_ylabel("initial north (m)")
    ax.set_aspect("equal")
    ax.legend(fontsize=7)
    save(fig, ax, "Initial positions by outcome", "initial_poses.png")

    judged = [r for r in results if "min_s_margin" in r]
    idx = [r["index"] for r in judged]
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(idx, [r["min_s_margin"] for r in judged], "o", label="min s margin")
    ax.plot(idx, [r["min_v_margin"] for r in judged], "s", label="min v margin (m/s)")
    ax.plot(idx, [r["min_input_margin"] for r in judged], "^", label="min input margin")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.axhline(-V_TOL, color="tab:red", lw=0.8, ls="--", label=f"v tolerance -{V_TOL}")
    ax.set_xlabel("flight")
    ax.set_ylabel("bound - |value|")
    ax.legend(fontsize=7)
    save(fig, ax, "Smallest margins per flight (truth)", "margins.png")

    windy = [r for r in results if _wind(r) is not None and "final_pose_error_m" in r]
    if windy:
        fig, ax = plt.subplots(figsize=(6, 4))
        for outcome, colour in colours.items():
            sel = [r for r in windy if r["outcome"] == outcome]
            if sel:
                ax.scatter([_wind(r) for r in sel], [r["final_pose_error_m"] for r in sel],
                           c=colour, label=outcome)  # fmt: skip
        ax.axhline(POSE_TOL_M, color="k", lw=0.8, ls="--", label=f"pass: {POSE_TOL_M} m")
        ax.set_xlabel("steady wind's push on the hovering vehicle (m/s^2)")
        ax.set_ylabel("final pose error (m, truth)")
        ax.set_yscale("log")
        ax.legend(fontsize=7)
        save(fig, ax, "Final pose error in wind", "wind.png")
    return names


def _min_v(margins: dict[str, float] | None) -> float | None:
    vals = [v for k, v in (margins or {}).items() if k.startswith("v") and math.isfinite(v)]
    return round(min(vals), 3) if vals else None


def report_markdown(summary: dict[str, Any], results: list[dict[str, Any]], cmd: str) -> str:
    s = summary
    lines = [
        "# Reliability campaign",
        "",
        f"Command: `{cmd}`",
        "",
        "| figure | value |",
        "|---|---|",
        f"| flights | {s['flights']} ({s['within_w_bar']} within w_bar, "
        f"{s['above_w_bar']} above) |",
        f"| passed within w_bar | {s['passed']} / {s['within_w_bar']} |",
        f"| of which converged | {s['converged']} |",
        f"| of which lost to a fault (target out of view while uncommanded, target-lost "
        f"failsafe handed back) | {s['lost_to_fault']} |",
        f"| bound violations within w_bar | {s['violations']} |",
        f"| hangs | {s['hangs']} |",
        f"| errors | {s['errors']} |",
        f"| t_converge median / p95 (s) | {s['t_converge_s_median']} / {s['t_converge_s_p95']} |",
        f"| final pose error p95 (m, within w_bar) | {s['pose_error_m_p95']} |",
        f"| flights in wind | {s['wind_flights']} |",
        f"| crossings within w_bar, by bound | {s['crossed_within_w_bar'] or 'none'} |",
        f"| above w_bar: passed / violations | {s['above_w_bar_passed']} / "
        f"{s['above_w_bar_violations']} |",
        f"| wall time | {s['wall_s']} s at jobs {s['jobs']}, {s['wall_s_per_flight']} s per "
        f"flight, {s['campaign_wall_s_per_flight']} s of campaign per flight |",
        "",
        "Margins are bound - |value| in the truth (velocity bound 0.5 m/s, crossing below "
        f"-{V_TOL}; inputs below -{U_TOL}) where the companion commands; failsafe windows "
        "(companion gone or link cut, from COM_OF_LOSS_T before the autopilot left OFFBOARD "
        "until servoing resumed with the target in view; or a pilot's mode) are reported apart; "
        "a bound the failsafe left crossed counts, once servoing resumed, only if it is "
        "crossed further before it is back inside.",
        "",
        "## Faults (injected / handled by the specified failsafe)",
        "",
        "| fault | injected | handled |",
        "|---|---|---|",
    ]
    for kind, f in s["faults"].items():
        lines.append(f"| {kind} | {f['injected']} | {f['handled']} |")
    lines += [
        "",
        "## Flights",
        "",
        "| # | outcome | w > w_bar | t_conv s | pose err m | min s | min v | min u | edge px |"
        " faults | failsafe s (min v there) | solve ms med/p99 | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        faults = ", ".join(f"{f['kind']}{'' if f['handled'] else ' (UNHANDLED)'}"
                           for f in r.get("faults", []))  # fmt: skip
        sm = r.get("solve_ms", {})
        lines.append(
            f"| {r['index']} | {r['outcome']} | {'yes' if r['above_w_bar'] else ''} | "
            f"{r.get('t_converge_s')} | {r.get('final_pose_error_m')} | {r.get('min_s_margin')} | "
            f"{r.get('min_v_margin')} | {r.get('min_input_margin')} | {r.get('min_edge_px')} | "
            f"{faults} | {r.get('failsafe_s')} ({_min_v(r.get('failsafe_margin_by'))}) | "
            f"{sm.get('median')}/{sm.get('p99')} | {r['wall_s']} |"
        )
    bad = [r for r in results if not r["passed"]]
    lines += ["", "## Violations and failures, with their replay commands", ""]
    if not bad:
        lines.append("None.")
    for r in bad:
        margins = {**(r.get("state_margin_by") or {}), **(r.get("input_margin_by") or {})}
        why = r.get("error") or ", ".join(
            f"{k} margin {margins.get(k)}"
            if k != "view"
            else f"target left view ({r.get('min_edge_px')} px)"
            for k in r.get("crossed", [])
        )
        if r["outcome"] == "fault_unhandled":
            why = "unhandled: " + ", ".join(f["kind"] for f in r["faults"] if not f["handled"])
        elif r["outcome"] == "not_converged":
            why = f"not converged (states {r.get('states')})"
        lines.append(
            f"- flight {r['index']} ({r['outcome']}{', above w_bar' if r['above_w_bar'] else ''})"
            f": {why}  \n  `{r['replay']}`"
        )
    lines += [
        "",
        "![convergence](convergence_hist.png) ![poses](initial_poses.png) ![margins](margins.png)"
        + (" ![wind](wind.png)" if s["wind_flights"] else ""),
        "",
    ]
    return "\n".join(lines)


def progress_line(done: int, total: int, results: list[dict[str, Any]], t0: float) -> str:
    elapsed = time.monotonic() - t0
    passed = sum(r["passed"] for r in results)
    eta = elapsed / done * (total - done) if done else math.nan
    return (
        f"[{done}/{total}] passed {passed} failed {done - passed} "
        f"elapsed {elapsed:.0f} s eta {eta:.0f} s"
    )


def write_report(
    results: list[dict[str, Any]], out: Path, t0: float, jobs: int, argv: list[str] | None
) -> int:
    """report.json, report.md and the plots in ``out``; the summary printed, JSON last."""
    results.sort(key=lambda r: r["index"])
    summary = summarise(results, time.monotonic() - t0, jobs)
    cmd = " ".join(["scripts/campaign.py", *(argv if argv is not None else sys.argv[1:])])
    plots = write_plots(results, out)
    (out / "report.json").write_text(
        json.dumps({"summary": summary, "plots": plots, "flights": results}, indent=1)
    )
    md = report_markdown(summary, results, cmd)
    (out / "report.md").write_text(md)
    print()
    print(md.split("## Flights")[0].rstrip())
    for r in results:
        if not r["passed"]:
            print(f"replay flight {r['index']} ({r['outcome']}): {r['replay']}")
    keys = ("flights", "passed", "violations", "hangs", "t_converge_s_median", "t_converge_s_p95")
    keys += ("pose_error_m_p95",)
    last = {k: summary[k] for k in keys}
    last.update({k: v for k, v in summary.items() if k not in keys and k != "faults"})
    print(json.dumps(last))
    return 0
