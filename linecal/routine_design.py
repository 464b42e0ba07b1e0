"""``linecal routine design``: the shortest routine whose every parameter the product's ceilings hold, chosen by
the line from its own station (servos, speeds, noise, slots) and site.

Three stages:

1. *Structure.* Three gyro rotations, one per sensor axis, each about a horizontal gimbal axis so that gravity
   measures the angle it really turned (x by roll, z by roll with the sensor on its side, y by tilt), at the
   servo's top speed, their still windows static poses of eq. 6 as well. Every such triple on the candidate
   grid is ordered for the servos' travel, and the shortest chains are completed greedily with static poses
   of the grid: each time the pose with the largest D-optimal gain (``information.PoseInformation``) per
   second it adds to the cycle (its cheapest insertion into the route, and its dwell), until the full model is
   identifiable with the residual degrees of freedom asked; the route is then improved by local search.
2. *Time.* The most promising structures go to the line's own prediction (``routine_prediction``: a nominal
   unit's ideal datasets through the real budget), every dwell and still window at its floor. While some
   parameter's U = 2u is beyond ``margin`` x its ceiling, the step that lowers the excess most per second it
   adds is taken: every dwell longer, one rotation's still windows longer, or one more static pose; then each
   is shortened again while the ceilings still hold, so none is longer than it must be.
3. *Verification.* Poses the fit does not use, reached from where the fit ends, each move turning one gimbal
   axis (each axis once where there are moves enough), the shortest in time.

The design with the shortest predicted cycle is the result; its routine is checked like any other
(``linecal routine check``).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from linecal.design_model import Design, DesignInputs, DesignOptions
from linecal.design_report import bounds, breakdown
from linecal.design_travel import (
    HOME,
    Angles,
    GimbalAxis,
    Node,
    SensorAxis,
    Spin,
    Still,
    Timing,
    Travel,
    exit_,
    improve_route,
)
from linecal.design_verify import choose_verification
from linecal.routine_check import routine_prediction, site_fields
from services.calibration.design import Nominal, field_world
from services.calibration.information import FieldSensor, PoseInformation
from shared.errors import LinecalError
from shared.kinematics import mounting_matrix, sensor_to_world
from shared.wire.messages import Pose
from stations.gimbal_travel import top_speed
from stations.routine import (
    GridStep,
    PosesStep,
    RotationStep,
    Routine,
    SettleDetection,
    VerifyPhase,
    plan_routine,
    rotation_sign,
)

#: Static poses a design may have at most before a structure is given up.
MAX_STATIC_POSES = 40
#: Rounds of lengthening before a structure is given up.
MAX_ROUNDS = 40


@dataclass
class Evaluated:
    """A routine and what the line's prediction says of it."""

    routine: Routine
    doc: dict[str, Any]
    excess: float
    worst: tuple[str, float]
    seconds: float


@dataclass
class _Chosen:
    """The best structure so far, with its times."""

    cycle_s: float
    routine: Routine
    fit: Evaluated
    why: dict[str, list[str]]
    nodes: list[Node]
    timing: Timing


def _grid(lo: float, hi: float, step: float) -> list[float]:
    first = np.ceil(lo / step - 1e-9) * step
    return [float(v) for v in np.arange(first, hi + 1e-9, step)]


class Designer:
    """One design (module doc): the station, the product, the options."""

    def __init__(self, inputs: DesignInputs, options: DesignOptions | None = None) -> None:
        self.inputs = inputs
        self.opts = options or DesignOptions()
        g = inputs.gimbal
        self.target = self.opts.margin / 2
        sd_max = self.opts.settle_gyro_sd_max_dps or round(2.25 * inputs.noise.gyro_dps, 2)
        self.settle = SettleDetection(gyro_sd_max_dps=sd_max, window_s=self.opts.settle_window_s)
        step = self.opts.grid_deg
        self.axes = {n: _grid(g.axis(n).low_deg, g.axis(n).high_deg, step) for n in ("pan", "roll", "tilt")}
        poses = [HOME] + [p for p in itertools.product(*self.axes.values()) if p != HOME]
        self.travel = Travel(g, inputs.servos, self.settle, [tuple(map(float, p)) for p in poses])  # type: ignore[misc]
        M = mounting_matrix(*g.mounting_deg)
        self.R = np.array([sensor_to_world(*p, M) for p in self.travel.poses])
        # one label per orientation (pan 180 and -180 are one): a design measures each at most once
        _, labels = np.unique(np.round(self.R, 6).reshape(len(self.R), 9) + 0.0, axis=0, return_inverse=True)
        self.orientation = labels.ravel()
        gravity, inclination, azimuth, _ = site_fields(inputs.site)
        nominal = Nominal.from_limits(inputs.product.limits(), gravity)
        rate = inputs.noise.rate_hz
        self.floor_n = max(1.0, round(self.opts.min_dwell_s * rate))
        sensors = {
            "accel": FieldSensor(np.array([0.0, 0.0, 1.0]), gravity, np.asarray(nominal.accel), np.zeros(3),
                                 inputs.noise.accel_mps2),
            "mag": FieldSensor(field_world(inclination, azimuth), 1.0, np.asarray(nominal.mag), np.zeros(3),
                               inputs.noise.mag)}
        self.info = PoseInformation(sensors, self.R, np.full(len(self.R), self.floor_n), self.opts.min_dof)
        self._cache: dict[str, Evaluated] = {}
        self.log: list[str] = []

    # -- structure ---------------------------------------------------------------------------------------
    def spins(self) -> dict[str, list[Spin]]:
        """Every rotation of the candidate grid, by sensor axis, both ways round."""
        g, travel, span = self.inputs.gimbal, self.travel, self.opts.rotation_deg
        out: dict[str, list[Spin]] = {"x": [], "y": [], "z": []}
        pans = [p for p in self.axes["pan"] if p % 90 == 0]
        ways: list[tuple[SensorAxis, GimbalAxis, list[tuple[float, float]]]] = [
            ("x", "roll", [(p, 0.0) for p in pans]), ("z", "roll", [(p, t) for p in pans for t in (-90.0, 90.0)]),
            ("y", "tilt", [(p, r) for p in pans for r in self.axes["roll"] if r % 180 == 0])]
        for axis, joint, others in ways:
            values = self.axes[joint]
            speed = top_speed(g, joint, self.inputs.servos) or None
            for (a, b), start in itertools.product(others, values):
                end = start + span
                if end > g.axis(joint).high_deg + 1e-9:
                    continue

                def at(v: float, a: float = a, b: float = b, joint: str = joint) -> Angles:
                    return (a, v, b) if joint == "roll" else (a, b, v)

                if at(start) not in travel.index or at(end) not in travel.index:
                    continue
                step = RotationStep(axis=axis, gimbal_axis=joint, start_deg=start, end_deg=end,
                                    pose=Pose(pan_deg=a, **({"tilt_deg": b} if joint == "roll" else {"roll_deg": b})))
                try:
                    rotation_sign(step, g.mounting_deg)
                except LinecalError:
                    continue
                spin = travel.spin(axis, joint, at(start), at(end), speed)
                out[axis] += [spin, spin.flipped()]
        return out

    def chains(self) -> list[list[Node]]:
        """The shortest orders of one rotation per axis, from home, by move time (the stills are the same)."""
        spins = self.spins()
        if not all(spins.values()):
            missing = [a for a, s in spins.items() if not s]
            raise LinecalError(f"no rotation about sensor {', '.join(missing)} fits this gimbal's ranges with "
                               f"{self.opts.rotation_deg:g} deg about a horizontal axis")
        W = self.travel.to_whole
        found: list[tuple[float, list[Node]]] = []
        for order in itertools.permutations("xyz"):
            A, B, C = (spins[a] for a in order)
            sa, ea, ma = (np.array([getattr(s, k) for s in A]) for k in ("start", "end", "move_s"))
            sb, eb, mb = (np.array([getattr(s, k) for s in B]) for k in ("start", "end", "move_s"))
            sc, mc = np.array([s.start for s in C]), np.array([s.move_s for s in C])
            total = ((W[0, sa] + ma)[:, None, None] + W[np.ix_(ea, sb)][:, :, None] + mb[None, :, None]
                     + W[np.ix_(eb, sc)][None, :, :] + mc[None, None, :])
            flat = total.ravel()
            keep = np.argsort(flat)[: self.opts.chains]
            for k in keep:
                i, j, m = np.unravel_index(k, total.shape)
                found.append((float(flat[k]), [A[i], B[j], C[m]]))
        found.sort(key=lambda f: f[0])
        return [nodes for _, nodes in found[: self.opts.chains]]

    def _samples(self, nodes: list[Node], t: Timing) -> tuple[list[int], list[float]]:
        rate = self.inputs.noise.rate_hz
        chosen: list[int] = []
        samples: list[float] = []
        for n in nodes:
            if isinstance(n, Spin):
                chosen += [n.start, n.end]
                samples += [float(round(t.still(n.axis) * rate))] * 2
            else:
                chosen.append(n.pose)
                samples.append(float(round(t.dwell_s * rate)))
        return chosen, samples

    def add_pose(self, nodes: list[Node], t: Timing) -> list[Node] | None:
        """``nodes`` with the static pose of the largest D-optimal gain per second added (module doc)."""
        chosen, samples = self._samples(nodes, t)
        gains = self.info.gains(chosen, samples, float(round(t.dwell_s * self.inputs.noise.rate_hz)))
        free = ~np.isin(self.orientation, self.orientation[chosen])
        candidates = np.flatnonzero(free)
        if not len(candidates):
            return None
        added_s, where = self.travel.insertion_s(nodes, candidates)
        score = gains[candidates] / (added_s + t.dwell_s)
        k = int(np.argmax(score))
        out = list(nodes)
        out.insert(int(where[k]), Still(int(candidates[k])))
        return out

    def complete(self, chain: list[Node], t: Timing) -> list[Node] | None:
        """The chain with static poses added until the full model is well identified (module doc)."""
        nodes = list(chain)
        while not self.info.shortfall(self._samples(nodes, t)[0]).ok:
            if sum(isinstance(n, Still) for n in nodes) >= MAX_STATIC_POSES:
                return None
            grown = self.add_pose(nodes, t)
            if grown is None:
                return None
            nodes = grown
        return improve_route(self.travel, nodes)

    # -- time --------------------------------------------------------------------------------------------
    def seconds(self, nodes: list[Node], t: Timing) -> float:
        """The fit's part of the cycle: every move, dwell and still window."""
        return self.travel.moves_s(nodes) + t.dwells_s(nodes)

    def routine(self, nodes: list[Node], t: Timing, verify: list[Angles] | None = None) -> Routine:
        """The route as a routine: each rotation a step, each run of static poses between them one ``poses``
        step, settle detection, and the verification at ``verify`` (None: none)."""
        steps: list[GridStep | PosesStep | RotationStep] = []
        run: list[list[float]] = []
        for n in [*nodes, None]:
            if isinstance(n, Still):
                run.append(list(self.travel.poses[n.pose]))
                continue
            if run:
                steps.append(PosesStep(poses_deg=run, dwell_s=t.dwell_s))
                run = []
            if isinstance(n, Spin):
                a, b = self.travel.poses[n.start], self.travel.poses[n.end]
                k = ("pan", "roll", "tilt").index(n.gimbal_axis)
                others = {f"{name}_deg": v for name, v in zip(("pan", "roll", "tilt"), a, strict=True)
                          if name != n.gimbal_axis and v}
                steps.append(RotationStep(axis=n.axis, gimbal_axis=n.gimbal_axis, start_deg=a[k], end_deg=b[k],
                                          still_s=t.still(n.axis), pose=Pose(**others), speed=n.speed,
                                          still_as_static=True))
        statics = sum(isinstance(n, Still) for n in nodes)
        description = (f"{statics + 6} static poses ({statics} and the rotations' 6 still windows) and x, y, z "
                       f"rotations of {self.opts.rotation_deg:g} deg about horizontal axes, designed for "
                       f"{self.inputs.product.name} at U within {self.opts.margin:g} x its ceilings")
        return Routine(name=self.opts.name, description=description, steps=steps, settle=self.settle,
                       verify=None if verify is None else VerifyPhase(
                           poses_deg=[list(v) for v in verify], dwell_s=self.opts.verify_dwell_s,
                           fit_wait_s=self.opts.verify_fit_wait_s))

    def evaluate(self, nodes: list[Node], t: Timing) -> Evaluated:
        """The line's prediction of the structure at these times (the verification left out: it does not
        move any parameter)."""
        routine = self.routine(nodes, t)
        key = routine.digest()
        if key not in self._cache:
            i = self.inputs
            doc = routine_prediction(routine, i.gimbal, i.noise, i.site, i.product, i.slots, i.servos)
            excess, worst = parameter_excess(doc, self.target)
            self._cache[key] = Evaluated(routine, doc, excess, worst, self.seconds(nodes, t))
        return self._cache[key]

    def allocate(self, nodes: list[Node]) -> tuple[list[Node], Timing, dict[str, list[str]]] | None:
        """Dwells and still windows (and poses) until every ceiling holds with the margin, then each as short
        again as the ceilings allow (module doc); None if no step helps."""
        o = self.opts
        t = Timing(o.min_dwell_s, tuple((n.axis, o.min_still_s) for n in nodes if isinstance(n, Spin)))
        why: dict[str, list[str]] = {}  # what was lengthened (or added), for which parameters
        here = self.evaluate(nodes, t)
        for _ in range(MAX_ROUNDS):
            if here.excess == 0:
                break
            steps: list[tuple[str, list[Node], Timing]] = [
                ("every dwell", nodes, replace(t, dwell_s=t.dwell_s * o.grow)),
                *((f"rotation {a}'s still windows", nodes, t.with_still(a, t.still(a) * o.grow)) for a, _ in t.still_s)]
            grown = self.add_pose(nodes, t)
            if grown is not None:
                steps.append(("one more static pose", grown, t))
            best: tuple[float, str, list[Node], Timing, Evaluated] | None = None
            for what, n2, t2 in steps:
                e = self.evaluate(n2, t2)
                gain = (here.excess - e.excess) / max(e.seconds - here.seconds, 1e-3)
                if best is None or gain > best[0]:
                    best = (gain, what, n2, t2, e)
            if best is None or not best[0] > 0:
                return None
            _, what, nodes, t, after = best
            if here.worst[0] not in why.setdefault(what, []):
                why[what].append(here.worst[0])
            here = after
        else:
            return None
        # each as short as the ceilings allow: a dwell cut by `shrink` more would break one
        groups: list[str] = ["dwell", *(a for a, _ in t.still_s)]
        for g in groups:
            while True:
                now = t.dwell_s if g == "dwell" else t.still(g)
                floor = o.min_dwell_s if g == "dwell" else o.min_still_s
                if now <= floor + 1e-9:
                    break
                shorter = max(floor, now * o.shrink)
                t2 = replace(t, dwell_s=shorter) if g == "dwell" else t.with_still(g, shorter)
                if self.evaluate(nodes, t2).excess > 0:
                    break
                t = t2

        def up(x: float) -> float:
            return round(float(np.ceil(x / o.round_s - 1e-9) * o.round_s), 9)  # no float dust in the file

        t = Timing(up(t.dwell_s), tuple((a, up(s)) for a, s in t.still_s))
        if self.evaluate(nodes, t).excess > 0:  # rounding up only lengthens: a prediction that disagrees is a bug
            raise LinecalError("the design's rounded times break a ceiling the unrounded ones held")
        return nodes, t, why

    # -- the whole design --------------------------------------------------------------------------------
    def design(self) -> Design:
        o = self.opts
        floor = Timing(o.min_dwell_s, (("x", o.min_still_s), ("y", o.min_still_s), ("z", o.min_still_s)))
        completed = []
        for chain in self.chains():
            nodes = self.complete(chain, floor)
            if nodes is not None:
                completed.append((self.seconds(nodes, floor), nodes))
        if not completed:
            raise LinecalError("no structure of rotations and grid poses identifies the full models; widen the grid "
                               "(grid_deg) or the gimbal's ranges")
        completed.sort(key=lambda c: c[0])
        unique: list[list[Node]] = []
        for _, nodes in completed:
            if nodes not in unique:
                unique.append(nodes)
        best: _Chosen | None = None
        for nodes in unique[: o.structures]:
            if best is not None and self.seconds(nodes, floor) >= best.fit.seconds:
                continue  # its fit at the floors is already no shorter than the best one's: lengthening cannot help
            got = self.allocate(nodes)
            if got is None:
                self.log.append(f"a structure of {len(nodes)} steps could not meet the ceilings")
                continue
            nodes, t, why = got
            routine = self.routine(nodes, t, self.verification(nodes, t))
            cycle = plan_routine(routine, self.inputs.gimbal, self.inputs.servos).cycle_s
            self.log.append(f"a structure of {len(nodes)} steps: {cycle:.1f} s")
            if best is None or cycle < best.cycle_s:
                best = _Chosen(cycle, routine, self.evaluate(nodes, t), why, nodes, t)
        if best is None:
            raise LinecalError(f"no structure meets every ceiling at margin {o.margin:g}; a larger margin, or "
                               "longer floors, or a product with wider ceilings")
        i = self.inputs
        doc = routine_prediction(best.routine, i.gimbal, i.noise, i.site, i.product, i.slots, i.servos)
        verify_s = plan_routine(best.routine, i.gimbal, i.servos).verify_s
        return Design(best.routine, doc, breakdown(self.travel, best.nodes, best.timing, verify_s),
                      bounds(self.travel, best.nodes, best.timing, o, self.target, best.fit.worst, best.why),
                      self.target, len(unique), o, self.log)

    def verification(self, nodes: list[Node], t: Timing) -> list[Angles]:
        fit = [self.travel.poses[p] for n in nodes for p in ((n.start, n.end) if isinstance(n, Spin) else (n.pose,))]
        last = self.travel.poses[exit_(nodes[-1])]
        return choose_verification(self.travel, last, fit, self.opts.verify_poses, self.opts.verify_move_deg,
                                   self.opts.verify_separation_deg, self.opts.verify_dwell_s)


def parameter_excess(doc: dict[str, Any], target: float) -> tuple[float, tuple[str, float]]:
    """How far a prediction's parameters are beyond ``target`` (u over the ceiling), summed, and the worst
    parameter with its ratio; infinite for a refused fit or a parameter not predicted."""
    if doc["refused"] or not doc["ratios"]:
        refused = "; ".join(f"{k}: {v}" for k, v in doc["refused"].items())
        return float("inf"), (f"a refused fit: {refused}", float("inf"))
    ratios = [(str(r["parameter"]), float("inf") if r["ratio"] is None else float(r["ratio"])) for r in doc["ratios"]]
    worst = max(ratios, key=lambda r: r[1])
    return float(sum(max(0.0, r - target) for _, r in ratios)), worst


def design_routine(inputs: DesignInputs, options: DesignOptions | None = None) -> Design:
    """The design (module doc)."""
    return Designer(inputs, options).design()
