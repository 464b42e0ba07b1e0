"""What a designed routine's file and the command say of it: the cycle's parts, what bounds it, the notes before
its steps."""

from __future__ import annotations

from linecal.design_model import Design, DesignOptions
from linecal.design_travel import Node, Spin, Still, Timing, Travel, entry, exit_
from shared.version import __version__
from stations.routine import PosesStep, RotationStep


def breakdown(travel: Travel, nodes: list[Node], t: Timing, verify_s: float) -> dict[str, float]:
    """The cycle's parts (s): the moves between poses (settles included), the rotations' own moves, the dwells,
    the still windows and the verification (its moves and dwells)."""
    here, legs = 0, 0.0
    for k, n in enumerate(nodes):
        legs += travel.leg_s(here, n, k == 0)
        here = exit_(n)
    return {"moves_s": legs, "rotations_s": sum(n.move_s for n in nodes if isinstance(n, Spin)),
            "dwells_s": sum(t.dwell_s for n in nodes if isinstance(n, Still)),
            "still_windows_s": sum(2 * t.still(n.axis) for n in nodes if isinstance(n, Spin)),
            "verification_s": verify_s}


def bounds(travel: Travel, nodes: list[Node], t: Timing, o: DesignOptions, target: float, worst: tuple[str, float],
           why: dict[str, list[str]]) -> list[str]:
    """What bounds the cycle, in sentences: the binding parameter, what was lengthened beyond its floor for
    which parameters (or that the structure alone bounds it), the longest move."""
    out = [f"binding parameter: {worst[0]}, u {worst[1]:.3f}x its ceiling (the design allows "
           f"{target:.3f}: U within {o.margin:g}x)"]
    longer = [f"dwells {t.dwell_s:g} s"] if t.dwell_s > o.min_dwell_s + 1e-9 else []
    longer += [f"rotation {a}'s still windows {s:g} s" for a, s in t.still_s if s > o.min_still_s + 1e-9]
    if longer or why:
        steps = "; ".join(f"{what} for {', '.join(params)}" for what, params in why.items())
        out.append(f"beyond the floors: {', '.join(longer) or 'none'} (the steps taken: {steps})")
    else:
        out.append(f"every dwell and still window at its floor ({o.min_dwell_s:g} s, {o.min_still_s:g} s): the "
                   f"structure bounds the cycle ({sum(isinstance(n, Still) for n in nodes)} static poses for "
                   f"{o.min_dof} residual degrees of freedom, and the rotations)")
    moves: list[tuple[float, str]] = []
    here = 0
    for k, n in enumerate(nodes):
        a, b = travel.poses[here], travel.poses[entry(n)]
        moves.append((travel.leg_s(here, n, k == 0), f"the move {a} -> {b} (pan, roll, tilt deg)"))
        if isinstance(n, Spin):
            s, e = travel.poses[n.start], travel.poses[n.end]
            moves.append((n.move_s, f"rotation {n.axis} by {n.gimbal_axis} {s} -> {e} at Maestro speed "
                                    f"{n.speed if n.speed is not None else 'its own'}"))
        here = exit_(n)
    seconds, what = max(moves)
    out.append(f"longest move: {what}, {seconds:.2f} s with its settle")
    return out


def design_header(design: Design, command: str) -> str:
    """The comment at the top of a designed routine's file: how it was made, its cycle, what bounds it."""
    o, p, b = design.options, design.prediction, design.breakdown
    parts = ", ".join(f"{k.removesuffix('_s').replace('_', ' ')} {v:.1f} s" for k, v in b.items())
    lines = [
        f"Designed by `{command}` (linecal {__version__}): the shortest routine the design found "
        f"(linecal/routine_design.py) whose every parameter's predicted U = 2u is within {o.margin:g} x the "
        f"product's ceiling ({p['product']}: u within {design.target_ratio:g} x), every axis excited, the full "
        f"models identified with {o.min_dof} residual degrees of freedom.",
        f"Predicted cycle {p['cycle_s']:.1f} s, the verification included (the station's wait for the fit comes on "
        f"top): {parts}; {p['units_per_hour']:.0f} units per hour per gimbal of {p['slots']} slot(s).",
        *design.bounds,
        "`linecal routine check` checks it; a station uses it with routine_file = \"<this file>\".",
    ]
    return "\n".join(line for line in lines if line)


def step_notes(design: Design) -> dict[int, str]:
    """A comment before each step of a designed routine: what it is there for."""
    out: dict[int, str] = {}
    for i, step in enumerate(design.routine.steps):
        if isinstance(step, RotationStep):
            speed = "its own speed" if step.speed is None else f"Maestro speed {step.speed}"
            out[i] = (f"gyro {step.axis}: turned {abs(step.end_deg - step.start_deg):g} deg by {step.gimbal_axis} at "
                      f"{speed} (as fast as its servo slews), about a horizontal axis, so that gravity measures the "
                      "angle it turned; its still windows are static poses of the accelerometer and magnetometer "
                      "fits too")
        elif isinstance(step, PosesStep):
            out[i] = ("static poses for the full models, each where it gave the most D-optimal information per second "
                      "it added to the cycle")
    return out
