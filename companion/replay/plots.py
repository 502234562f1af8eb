"""Replay figures (matplotlib Agg): thrust and hover-thrust estimates, height, DOB estimate."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plot_replay"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _shade(ax, result: Any) -> None:
    for s in result.segments:
        ax.axvspan(s.t_start_s, s.t_end_s, color="tab:green", alpha=0.07, lw=0)
    for t, kind in result.log.events:
        ax.axvline(t, color="k", lw=0.8, ls=":")
        ax.text(t, 1.0, f" {kind}", transform=ax.get_xaxis_transform(), fontsize=7, va="top")


def _legend(ax) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no data in the log", transform=ax.transAxes, ha="center", va="center")


def plot_replay(result: Any, out_dir: Path) -> list[Path]:
    """Write ``hover_thrust.png`` (thrust and estimates), ``z.png`` (height) and, when the DOB ran,
    ``disturbance.png``; returns the paths. Nothing is drawn for a log without airborne data
    beyond the height and thrust it holds."""
    plt = _pyplot()
    log = result.log
    paths: list[Path] = []
    view = None
    if result.segments:
        view = (result.segments[0].t_start_s - 1.0, result.segments[-1].t_end_s + 1.0)

    def clip(t: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if view is None or t.size == 0:
            return t, v
        keep = (t >= view[0]) & (t <= view[1])
        return t[keep], v[keep]

    fig, ax = plt.subplots(figsize=(9, 4))
    if len(log.thrust_norm):
        ax.plot(*clip(log.thrust_norm.t_s, log.thrust_norm.value), lw=0.6, color="0.6",
                label=f"thrust setpoint ({log.thrust_source.split(' ')[0]})")
    for name in result.traces:
        tr = result.joined(name)
        if len(tr.t_s):
            ax.plot(tr.t_s, tr.hover_thrust_norm, lw=1.0 if tr.smoothed_norm is not None else 1.3,
                    label=f"{name} hover-thrust estimate")
        if tr.smoothed_norm is not None and len(tr.t_s):
            ax.plot(tr.t_s, tr.smoothed_norm, lw=1.6, label=f"{name}, zero-phase smoothed")
    if len(log.px4_hover_thrust):
        ax.plot(*clip(log.px4_hover_thrust.t_s, log.px4_hover_thrust.value), lw=1.1, ls="--",
                label="PX4 hover_thrust_estimate")
    _shade(ax, result)
    ax.set_xlabel("log time [s]")
    ax.set_ylabel("normalised thrust")
    ax.set_title(f"{log.path.name}: thrust and hover-thrust estimates")
    ax.grid(alpha=0.3)
    _legend(ax)
    fig.tight_layout()
    paths.append(out_dir / "hover_thrust.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 3.2))
    if len(log.z_ned_m):
        t, z = clip(log.z_ned_m.t_s, log.z_ned_m.value)
        ax.plot(t, -z, lw=1.0, label="height (-z NED, local position)")
    _shade(ax, result)
    ax.set_xlabel("log time [s]")
    ax.set_ylabel("height, up [m]")
    ax.set_title("height")
    ax.grid(alpha=0.3)
    _legend(ax)
    fig.tight_layout()
    paths.append(out_dir / "z.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    dob = result.joined("cdob") if "cdob" in result.traces else None
    if dob is not None and dob.d_hat_n is not None and len(dob.t_s):
        fig, ax = plt.subplots(figsize=(9, 3.2))
        unit = "N" if result.mass_known else f"N (nominal mass {result.mass_kg:g} kg)"
        ax.plot(dob.t_s, dob.d_hat_n, lw=1.2, label="replayed DOB estimate d_hat")
        _shade(ax, result)
        ax.set_xlabel("log time [s]")
        ax.set_ylabel(f"d_hat, z up [{unit}]")
        ax.set_title("conventional DOB estimate (a hanging box is negative)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        paths.append(out_dir / "disturbance.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths
