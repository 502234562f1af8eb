"""The pickup campaign's report: outcome and figure tables, the Pareto table and figures.

Figures a user reads at a glance: for the first world, each mode's height and thrust against
time over the pickup (phases shaded, the box's lift-off marked, axes sized to the pickup, not to
the landing), and the Pareto figure (median total pickup peak against median pickup time, one
point per mode and lift speed).
"""

from __future__ import annotations

import math
from pathlib import Path

__all__ = ["pickup_figure", "write_pickup_report"]

_SHADE = {"grab": "#dddddd", "pull": "#f4d8a8", "lift": "#cfe3f7", "carry": "#e4f2d9", "place": "#f2d9e4",
          "release": "#eeeeaa", "climb": "#e0e0f4"}


def _mm(v) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{1000 * v:.1f}"


def _s(v) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.2f}"


def _tables(doc: dict) -> str:
    lines = ["| mode @ lift speed | n | delivered | snag | missed | refused | crashed | aborted | total peak pickup "
             "median / p90 (mm) | box-induced median / p90 (mm) | total peak place median (mm) | pickup time "
             "median (s) | saturated median (s) | touchdown speed median (m/s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, s in doc["summary"].items():
        o = s["outcomes"]

        def rate(name: str) -> str:
            r = o[name]
            return f"{r['k']} ({100 * r['ci95'][0]:.0f}-{100 * r['ci95'][1]:.0f} %)"

        lines.append(f"| {key} | {s['n']} | {rate('delivered')} | {rate('snag')} | {rate('missed')} | "
                     f"{rate('refused')} | {rate('crashed')} | {rate('aborted')} | "
                     f"{_mm(s['total_peak_pickup_m']['median'])} / {_mm(s['total_peak_pickup_m']['p90'])} | "
                     f"{_mm(s['box_induced_peak_m']['median'])} / {_mm(s['box_induced_peak_m']['p90'])} | "
                     f"{_mm(s['total_peak_place_m']['median'])} | {_s(s['pickup_duration_s']['median'])} | "
                     f"{_s(s['saturated_s']['median'])} | {_s(s['box_touchdown_speed_m_s']['median'])} |")
    lines += ["", "## paired against cdob (worlds where both delivered)", "",
              "Ratio mode / cdob world by world (cdob's peak floored at 1 mm), median (p90); the fraction of "
              "worlds where the mode's peak is the smaller.", "",
              "| mode @ lift speed | pairs | total peak pickup ratio | smaller | total peak place ratio | smaller | "
              "box-induced ratio | smaller |", "|---|---|---|---|---|---|---|---|"]
    for key, r in doc.get("paired", {}).items():
        cells = []
        for peak in ("total_peak_pickup_m", "total_peak_place_m", "box_induced_peak_m"):
            p = r[peak]
            if not p["n"]:
                cells += ["-", "-"]
                continue
            cells += [f"{p['ratio_median']:.2f} ({p['ratio_p90']:.2f})", f"{p['smaller_fraction']:.2f}"]
        lines.append(f"| {key} | {r['n']} | " + " | ".join(cells) + " |")
    lines += ["", "## pareto", "", "| mode | lift speed (m/s) | total peak pickup median (mm) | p90 (mm) | "
              "pickup time median (s) | crash rate | snag rate |", "|---|---|---|---|---|---|---|"]
    for r in doc["pareto"]:
        lines.append(f"| {r['mode']} | {r['lift_speed_m_s']:g} | {_mm(r['total_peak_pickup_m_median'])} | "
                     f"{_mm(r['total_peak_pickup_m_p90'])} | {_s(r['pickup_duration_s_median'])} | "
                     f"{r['crash_rate']:.3f} | {r['snag_rate']:.3f} |")
    return "\n".join(lines)


def pickup_figure(flights: list[dict], out: Path, *, estimated: bool = False) -> Path:
    """Height and thrust against time over the pickup, one column per flight (phases shaded, the box's
    lift-off dashed); ``estimated``: the heights are the companion's estimates, not the truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    speed = flights[0]["lift_speed_m_s"]
    flights = [f for f in flights if f["lift_speed_m_s"] == speed]
    fig, axes = plt.subplots(2, len(flights), figsize=(4.2 * len(flights), 5.5), squeeze=False, sharex="col")
    for j, f in enumerate(flights):
        s = f["signals"]
        t = np.asarray(s["t_mission_s"])
        lo = (f.get("grab_mission_s") or t[0]) - 0.5
        lift = f.get("lift_mission_s")
        hi = (lift + 1.875 * 0.5 / speed + 2.5) if lift is not None and math.isfinite(lift) else lo + 6.0
        sel = (t >= lo) & (t <= hi)
        ax_z, ax_th = axes[0][j], axes[1][j]
        for ax in (ax_z, ax_th):
            start = None
            for k in np.flatnonzero(sel):
                ph = s["phase"][k]
                if start is None or ph != s["phase"][start]:
                    if start is not None and s["phase"][start] in _SHADE:
                        ax.axvspan(t[start], t[k], color=_SHADE[s["phase"][start]], lw=0)
                    start = k
            if start is not None and s["phase"][start] in _SHADE:
                ax.axvspan(t[start], t[np.flatnonzero(sel)[-1]], color=_SHADE[s["phase"][start]], lw=0)
            lift_off = f.get("lift_off_mission_s")
            if lift_off is not None and math.isfinite(lift_off):
                ax.axvline(lift_off, color="k", ls="--", lw=1)
        ax_z.plot(t[sel], np.asarray(s["ref_z_m"])[sel], "k:", lw=1, label="reference")
        ax_z.plot(t[sel], np.asarray(s["z_m"])[sel], "C0", lw=1.2,
                  label="height (estimate)" if estimated else "height (truth)")
        ax_th.plot(t[sel], np.asarray(s["thrust_norm"])[sel], "C3", lw=1)
        ax_z.set_title(f"{f['mode']}: {f['outcome']}, peak {_mm(f['total_peak_pickup_m'])} mm")
        ax_th.set_xlabel("mission time [s]")
        if j == 0:
            ax_z.set_ylabel("height [m]")
            ax_th.set_ylabel("thrust [0..1]")
            ax_z.legend(loc="upper left", fontsize=8)
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    # the phases' key below the panels, where it hides no curve
    fig.legend(handles=[Patch(color=c, label=p) for p, c in _SHADE.items()]
               + [Line2D([], [], color="k", ls="--", lw=1, label="box lifts off")],
               loc="lower center", ncol=len(_SHADE) + 1, fontsize=8, frameon=False)
    fig.suptitle(f"the pickup at {speed:g} m/s, one flight per mode (phases shaded; dashed: the box lifts off the shelf)")
    fig.tight_layout(rect=(0.0, 0.05, 1.0, 1.0))
    path = out / "fig_pickup.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _pareto_figure(doc: dict, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2))
    modes = sorted({r["mode"] for r in doc["pareto"]})
    for i, mode in enumerate(modes):
        rows = [r for r in doc["pareto"] if r["mode"] == mode and r["pickup_duration_s_median"] is not None
                and r["total_peak_pickup_m_median"] is not None]
        xs = [r["pickup_duration_s_median"] for r in rows]
        ys = [1000 * r["total_peak_pickup_m_median"] for r in rows]
        # modes that fly alike (idob without a pull plan is cdob) stay visible: own marker and line
        # style, hollow and smaller markers over the first mode's
        ax.plot(xs, ys, marker="osD^v<>"[i % 7], ls=("-", "--", ":", "-.")[i % 4], color=f"C{i}", label=mode,
                mfc=f"C{i}" if i == 0 else "none", ms=max(10 - 2 * i, 4))
        for r, x, y in zip(rows, xs, ys):
            ax.annotate(f"{r['lift_speed_m_s']:g}", (x, y), fontsize=7, color=f"C{i}",
                        xytext=(5, 4 if i % 2 == 0 else -10), textcoords="offset points")
    from matplotlib.ticker import ScalarFormatter

    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(ScalarFormatter())
    ax.yaxis.set_minor_formatter(ScalarFormatter())
    ax.set_xlabel("pickup time, median [s]")
    ax.set_ylabel("total height peak over the pickup, median [mm]")
    ax.set_title("one point per lift speed (m/s, labelled)", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    path = out / "fig_pareto.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_pickup_report(doc: dict, first: list[dict], out: Path, *, figures: bool = True) -> Path:
    """Write ``report.md`` (and its figures) for a pickup campaign document."""
    s = doc["settings"]
    parts = [f"# Pickup campaign: {s['world']}, n = {s['n']}, seed {s['seed']}", "",
             "Outcome counts with 95 % Wilson intervals; height figures are the TRUE |z - z_ref| (total) and "
             "its difference to the empty-gripper run (box-induced), over the grab to 2 s after the lift's end.",
             "", _tables(doc)]
    if figures:
        if first:
            parts += ["", f"![pickup]({pickup_figure(first, out).name})"]
        parts += ["", f"![pareto]({_pareto_figure(doc, out).name})"]
    path = out / "report.md"
    path.write_text("\n".join(parts) + "\n")
    return path
