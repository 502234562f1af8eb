"""``report.md`` and figures of a campaign (matplotlib Agg): CDFs, ratio vs world factors, worst samples."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from companion.report import format_cell

__all__ = ["BREAKDOWN", "breakdown", "write_report"]

FACTORS = ("box_mass_kg", "onset_delay_s", "release_delay_s", "transient_s", "mass_scale", "thrust_scale",
           "motor_time_constant_s", "noise_scale", "gust_peak_m_s", "gust_duration_s")


def _fmt(v, digits: int = 4) -> str:
    return format_cell(v, digits)


def _plain_log_labels(axis: Any) -> None:
    """Label a log axis with plain numbers (0.4, 2, 10) instead of powers of ten: easier to read,
    and drawing the default's typeset labels was most of the figures' time."""
    from matplotlib.ticker import FuncFormatter

    plain = FuncFormatter(lambda v, _pos: f"{v:g}")
    axis.set_major_formatter(plain)
    axis.set_minor_formatter(plain)


def _figures(doc: dict, out: Path, ratios: dict, image_modes: tuple[str, ...]) -> list[str]:
    from companion.report import _pyplot

    plt = _pyplot()
    flights = doc["flights"]
    names = []
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for mode in dict.fromkeys(f["mode"] for f in flights):
        v = np.sort([f["box_induced_peak_m"] for f in flights if f["mode"] == mode
                     and f["box_induced_peak_m"] is not None and math.isfinite(f["box_induced_peak_m"])])
        if v.size:
            ax.step(v * 1000.0, np.arange(1, v.size + 1) / v.size, where="post", label=mode)
    ax.set_xscale("log")
    _plain_log_labels(ax.xaxis)
    ax.set_xlabel("box-induced peak [mm]")
    ax.set_ylabel("fraction of samples")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    ax.set_title("CDF of the box-induced peak per mode")
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.12, top=0.92)  # fixed: tight_layout took ~1 s a figure
    fig.savefig(out / "fig_cdf.png", dpi=110)
    plt.close(fig)
    names.append("fig_cdf.png")
    world = {f["sample"]: f["world"] for f in flights}
    for mode in (m for m in ratios if m in image_modes):
        pairs = ratios[mode]
        fig, axes = plt.subplots(2, 5, figsize=(16, 6), sharey=True)
        r = np.array([p[1] for p in pairs])
        for ax, fac in zip(axes.flat, FACTORS):
            x = np.array([float(world[s][fac]) for s, _ in pairs])
            missed = np.array([bool(world[s]["missed_grasp"]) for s, _ in pairs])
            ax.scatter(x[~missed], r[~missed], s=8)
            ax.scatter(x[missed], r[missed], s=14, marker="x", label="missed grasp")
            ax.set_yscale("log")
            _plain_log_labels(ax.yaxis)
            ax.axhline(1.0, color="k", lw=0.8)
            ax.set_xlabel(fac)
        axes[0, 0].set_ylabel(f"{mode} / best feedback baseline")
        axes[1, 0].set_ylabel(f"{mode} / best feedback baseline")
        fig.suptitle(f"{mode}: paired ratio of box-induced peaks vs each world factor")
        fig.subplots_adjust(left=0.06, right=0.99, bottom=0.09, top=0.92, wspace=0.08, hspace=0.3)
        name = f"fig_ratio_{mode}.png"
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        names.append(name)
    return names


def _plans_line(timing: dict) -> str:
    """The report's sentence on the plans: how many were synthesised and how many read from the plan cache."""
    if not timing.get("plans"):
        return ""
    return (f" Plans: {timing['plans']} ({timing.get('plans_synthesised', 0)} synthesised, "
            f"{timing.get('plans_from_disk_cache', 0)} from the plan cache).")


#: World factors the paired ratios are broken down by: (record key, column title).
BREAKDOWN = (("predicted_class", "predicted class"), ("shape", "load shape"))


def breakdown(pairs: list[tuple[int, float]], world: dict[int, dict], key: str) -> list[tuple[Any, dict]]:
    """Paired ratios grouped by one world factor: ``[(value, {n, median, p90, worse})]``, sorted by value.

    ``pairs``: (sample, ratio); ``world``: each sample's world record; ``worse``: the fraction of
    the group's samples with a ratio above 1.
    """
    groups: dict[Any, list[float]] = {}
    for sample, r in pairs:
        groups.setdefault(world[sample].get(key), []).append(r)
    out = []
    for value in sorted(groups, key=lambda v: (v is None, str(v))):
        a = np.asarray(groups[value], dtype=float)
        out.append((value, {"n": int(a.size), "median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
                            "worse": float(np.mean(a > 1.0 + 1e-12))}))
    return out


def _breakdown(ratios: dict, world: dict[int, dict], image_modes: tuple[str, ...]) -> list[str]:
    lines: list[str] = []
    for mode in (m for m in ratios if m in image_modes and ratios[m]):
        for key, title in BREAKDOWN:
            lines += ["", f"{mode} against the best feedback mode, by {title}:", "",
                      f"| {title} | n | ratio median | ratio p90 | worse fraction |", "|---|---|---|---|---|"]
            for value, g in breakdown(ratios[mode], world, key):
                lines.append(f"| {_fmt(value)} | {g['n']} | {_fmt(g['median'], 3)} | {_fmt(g['p90'], 3)} | "
                             f"{_fmt(g['worse'], 3)} |")
    return lines


def write_report(doc: dict, out: Path, *, ratios: dict, image_modes: tuple[str, ...], figures: bool = True) -> Path:
    """Write ``out/report.md`` (and its figures) from a campaign document.

    ``ratios``: per mode, (sample, paired ratio) pairs; ``image_modes``: the modes to plot against the world.
    """
    st = doc["settings"]
    lines = ["# Campaign", "",
             f"{st['samples_done']} of {st['n']} samples{' (INTERRUPTED: partial)' if st['interrupted'] else ''}, "
             f"seed {st['seed']}, modes {', '.join(st['modes'])}, world `{st['world_file']}`, engine {st['engine']} "
             f"x {st['workers']}. {len(doc['flights'])} flights in {doc['elapsed_s']:.1f} s "
             f"({_fmt(doc['flights_per_s'], 3)} flights/s, no-box runs and perception included)."
             + _plans_line(doc.get("timing", {})), "",
             "Box-induced peak: max |e_z - e_z_nobox| over [grasp, release + 2 s], against the same feedback loop "
             "flown without a box in the same world and seed.", "",
             "| mode | n | crash rate | median [mm] | p90 [mm] | p99 [mm] | max [mm] | thrust noise [%] |",
             "|---|---|---|---|---|---|---|---|"]
    for mode, s in doc["summary"].items():
        b = s["box_induced_peak_m"]
        mm = [None if b[k] is None else 1000.0 * b[k] for k in ("median", "p90", "p99", "max")]
        lines.append(f"| {mode} | {s['n']} | {_fmt(s['crash_rate'], 3)} | " + " | ".join(_fmt(v, 3) for v in mm)
                     + f" | {_fmt(s['thrust_noise_pct_median'], 3)} |")
    lines += ["", "Paired against the best feedback (non-image) mode flown in the same sample:", "",
              "| mode | n | ratio median | ratio p90 | worse fraction |", "|---|---|---|---|---|"]
    for mode, p in doc["paired"].items():
        lines.append(f"| {mode} | {p['n']} | {_fmt(p['ratio_median'], 3)} | {_fmt(p['ratio_p90'], 3)} | "
                     f"{_fmt(p['worse_fraction'], 3)} |")
    h2h = doc.get("lstm_contribution")
    if h2h:
        lines += ["", f"What the LSTM adds: {h2h['mode']} (plan from the LSTM's d_p) against {h2h['other']} (plan "
                  "from d_out directly), sample by sample (ratio < 1: the LSTM helps):", "",
                  "| n | ratio median | p10 | p90 | median diff [mm] | mean diff [mm] | max abs diff [mm] | "
                  "lower (> 1 %) | higher (> 1 %) | Wilcoxon p |", "|" + "---|" * 10,
                  f"| {h2h['n']} | {_fmt(h2h['ratio_median'], 4)} | {_fmt(h2h['ratio_p10'], 4)} | "
                  f"{_fmt(h2h['ratio_p90'], 4)} | {_fmt(1000.0 * h2h['diff_median_m'], 3)} | "
                  f"{_fmt(1000.0 * h2h['diff_mean_m'], 3)} | {_fmt(1000.0 * h2h['max_abs_diff_m'], 3)} | "
                  f"{_fmt(h2h['lower_fraction'], 3)} | {_fmt(h2h['higher_fraction'], 3)} | "
                  f"{_fmt(h2h['p_value'], 3)} |"]
    world = {f["sample"]: f["world"] for f in doc["flights"]}
    lines += _breakdown(ratios, world, image_modes)
    for mode in (m for m in ratios if m in image_modes):
        worst = sorted(ratios[mode], key=lambda p: -p[1])[:5]
        lines += ["", f"Five worst samples of {mode} (ratio to the best feedback mode):", "",
                  "| sample | ratio | class | predicted | mass [kg] | onset [s] | transient [s] | shape | missed | "
                  "mass x | thrust x | tau [s] | noise x | gust [m/s] |", "|" + "---|" * 14]
        for s, r in worst:
            w = world[s]
            lines.append(f"| {s} | {_fmt(r, 3)} | {w['box_class']} | {_fmt(w['predicted_class'])} | "
                         f"{_fmt(w['box_mass_kg'], 3)} | {_fmt(w['onset_delay_s'], 3)} | {_fmt(w['transient_s'], 3)} | "
                         f"{w['shape']} | {_fmt(w['missed_grasp'])} | {_fmt(w['mass_scale'], 3)} | "
                         f"{_fmt(w['thrust_scale'], 3)} | {_fmt(w['motor_time_constant_s'], 3)} | "
                         f"{_fmt(w['noise_scale'], 3)} | {_fmt(w['gust_peak_m_s'], 3)} |")
    lines += ["", f"Replay one: `companion campaign --replay-sample {out} I`.", ""]
    if figures and doc["flights"]:
        for name in _figures(doc, out, ratios, image_modes):
            lines += [f"![{name}]({name})", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
