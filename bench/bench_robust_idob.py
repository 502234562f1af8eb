"""Robust image-based feed-forward vs the scheduled plan vs the conventional DOB, per world.

Worlds (the stub's :class:`sitl_stub.params.PayloadParams`, seed 1, in-process flights with
``lab.inprocess`` on the loop ``idob`` flies, cdob's velocity DOB): matched (0.5 kg, smoothstep
over 1 s, no delay), onset delay 0.1..0.4 s (release on time), transient 0.5 / 1.5 s, mass 0.45 /
0.55 kg, the linear / exponential / strap shapes, a release 0.2 s late, missed grasp. The plan is
the flight's look-ahead plan for the 0.5 kg class (carry 10 s). Figure: the box-induced peak
height error ``max |e_z - e_z(no box, no feed-forward)|`` over the carry (grasp) and after the
release command (release), m.

Goals: robust (``idob``, waiting for the detected onset) below cdob in every world (the larger
of the two peaks); below the scheduled plan (``idob-scheduled``) wherever the timing or shape
differs from the plan's (the matched and the mass-only worlds have the plan's timing: there the
wait for the detection costs); nothing flown on a missed grasp.

Run: ``python -m bench.run robust_idob``.
"""

from __future__ import annotations

from bench.common import Row

NAME = "robust_idob"


def worlds():
    """(name, PayloadParams overrides, box mass) for each world of the table."""
    out = [("matched", {}, 0.5)]
    out += [(f"onset {d:.1f} s", {"onset_delay_s": d}, 0.5) for d in (0.1, 0.2, 0.3, 0.4)]
    out += [(f"transient {t:.1f} s", {"transient_s": t}, 0.5) for t in (0.5, 1.5)]
    out += [("mass 0.45 kg", {}, 0.45), ("mass 0.55 kg", {}, 0.55)]
    out += [(f"{s} shape", {"shape": s}, 0.5) for s in ("linear", "exponential", "strap")]
    out += [("release 0.2 s late", {"release_delay_s": 0.2}, 0.5), ("missed grasp", {"missed_grasp": True}, 0.5)]
    return out


def run(quick: bool) -> list[Row]:
    import dataclasses

    import numpy as np

    from companion.control.certificate import design_feedforward
    from companion.control.learning import flight_tracking_loop
    from companion.control.pipeline import config_for_mode
    from companion.control.profile import DisturbanceProfile
    from companion.idob import PlanFeedforward, robust_feedforward, synthesis_params
    from lab.inprocess import simulate_payload_hover
    from sitl_stub.params import StubParams

    cfg = config_for_mode("idob")
    loop = flight_tracking_loop(cfg, actuator_time_constant_s=cfg.vehicle.motor_time_constant_s)
    d_p = DisturbanceProfile().box_force_n(0.5, ts_s=loop.ts_s, t_carry_s=10.0)
    plan = design_feedforward(d_p, loop, params=synthesis_params("lookahead", cfg))
    nobox = simulate_payload_hover(cfg, seed=1, payload_mass_kg=0.0)

    def peaks(res):
        t, d = res.t_s, np.abs(res.e_z_m - nobox.e_z_m)
        return float(d[(t >= 5) & (t < 15)].max()), float(d[t >= 15].max())

    rows: list[Row] = []
    base = StubParams()
    for name, over, mass in worlds():
        sp = dataclasses.replace(base, payload=dataclasses.replace(base.payload, **over))
        got = {}
        for ctl in ("cdob", "idob-scheduled", "idob"):
            ff = {"cdob": None, "idob-scheduled": PlanFeedforward(plan, 1000),
                  "idob": robust_feedforward(PlanFeedforward(plan, 1000), cfg)}[ctl]
            got[ctl] = peaks(simulate_payload_hover(cfg, sp, seed=1, payload_mass_kg=mass, feedforward=ff))
        cdob, sched, rob = (max(got[c]) for c in ("cdob", "idob-scheduled", "idob"))
        for ctl, (g, r) in got.items():
            goal, ok = "", None
            if ctl == "idob":
                if name == "missed grasp":  # cdob's box-induced peak is 0 there: nothing flown is the goal
                    goal, ok = "0 (nothing flown)", rob < 1e-9
                elif name == "matched" or name.startswith("mass"):  # the plan's timing: the wait costs
                    goal, ok = "< cdob", rob < cdob
                else:
                    goal, ok = "< cdob and < scheduled", rob < min(cdob, sched)
            rows.append(Row(NAME, f"{name}: {ctl} grasp peak", g, "m", goal, ok))
            rows.append(Row(NAME, f"{name}: {ctl} release peak", r, "m"))
    return rows
