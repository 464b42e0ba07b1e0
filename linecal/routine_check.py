"""``linecal routine check``'s figures: whether a routine can run on a gimbal, its cycle time, and every
parameter's predicted standard deviation against the product's limits (``services.calibration.design``)."""

from __future__ import annotations

import math
from typing import Any

from shared.errors import LinecalError


def servo_timing(cfg: Any) -> Any:
    """The simulated servos' slew rates and ring-down when the station file has a [simulator]."""
    if cfg is None or cfg.simulator is None:
        return None

    from stations.gimbal_travel import ServoTiming
    from stations.sim.physics import HS645MG, HS785_2TO1

    servos = {"pan": HS785_2TO1, "roll": HS785_2TO1, "tilt": HS645MG} | {str(k): v for k, v in
                                                                         cfg.simulator.servos.items()}
    # a second-order servo's oscillation decays within 2 % in 4 / (damping * natural angular frequency)
    ring_s = max(4 / (s.damping * 2 * math.pi * s.natural_hz) for s in servos.values())
    return ServoTiming(slew_dps={n: s.slew_dps for n, s in servos.items()}, ring_s=ring_s)


def site_fields(site: Any) -> tuple[float, float, float, dict[str, Any] | None]:
    """The site's gravity (m/s^2), the Earth field's inclination and azimuth from the gimbal's x axis at pan 0
    (deg) and the field as the World Magnetic Model gives it; without a site 9.81 m/s^2 and the simulator's
    70 deg inclination towards x."""
    if site is None:
        return 9.81, 70.0, 0.0, None
    mf = site.magnetic_field()
    # world x is the gimbal's x at pan 0; without its heading it points to magnetic north
    azimuth = 0.0 if site.heading_deg is None else site.heading_deg - mf.declination_deg
    return site.gravity_mps2(), mf.inclination_deg, azimuth, mf.model_dump()


def _finite(x: float) -> float | None:

    return float(x) if math.isfinite(x) else None


def routine_prediction(routine: Any, gimbal: Any, noise: Any, site: Any, product: Any, slots: int,
                       servos: Any = None, nominal: Any = None) -> dict[str, Any]:
    """Everything ``linecal routine check`` says about one routine, as a JSON-ready dict: the checks, the
    cycle time and units per hour, every parameter's predicted sd (calibration.json's units), the worst
    parameter against the product's limits and what the site leaves poorly excited. ``nominal`` (a
    ``design.Nominal``) replaces the product's nominal gains (and a zero bias)."""
    from services.calibration.design import (
        Noise,
        Nominal,
        Prediction,
        Rotation,
        SensorPrediction,
        StaticPose,
        parameter_ratios,
        predict,
        worst_parameter,
    )
    from services.calibration.ideal import routine_budget
    from shared.kinematics import mounting_matrix, sensor_to_world
    from shared.site import NORMAL_GRAVITY_SD_MPS2
    from stations.routine import check_routine, plan_routine, quantised_turn, rotation_axis_world

    check = check_routine(routine, gimbal, servos)
    plan = plan_routine(routine, gimbal, servos)
    M = mounting_matrix(*gimbal.mounting_deg)
    poses = [StaticPose(sensor_to_world(p.pose.pan_deg, p.pose.roll_deg, p.pose.tilt_deg, M),
                        max(1, round(p.seconds * noise.rate_hz)), p.label) for p in plan.static]
    rotations = []
    for r in plan.rotations:
        st = r.step
        try:
            angle, _ = quantised_turn(st, gimbal)  # as the agent states it
        except LinecalError:
            continue  # a problem check_routine reports; the rotation cannot run, so it predicts nothing
        if angle == 0:
            continue
        still = max(1, round(st.still_s * noise.rate_hz))
        start = st.start_pose()
        rotations.append(Rotation("xyz".index(st.axis), angle, max(1, round(r.move_s * noise.rate_hz)), still, still,
                                  rotation_axis_world(st), r.label,
                                  sensor_to_world(start.pan_deg, start.roll_deg, start.tilt_deg, M)))
    gravity, inclination, azimuth, field_doc = site_fields(site)
    if nominal is None:
        nominal = Nominal.from_limits(product.limits() if product is not None else None, gravity)
    sensor_noise = Noise(noise.accel_mps2, noise.mag, noise.gyro_dps, noise.rate_hz)
    pred = predict(poses, rotations, sensor_noise, gravity, inclination, azimuth, nominal=nominal)
    # the whole budget, as the line fits (the full models, the measured turns): what the records will state
    gravity_sd = NORMAL_GRAVITY_SD_MPS2 if site is not None else 0.0
    budget = routine_budget(poses, rotations, sensor_noise, gravity, gravity_sd, inclination, azimuth, nominal)
    def combined(kind: str) -> SensorPrediction:
        g, b = getattr(budget, kind).total
        return SensorPrediction((float(g[0]), float(g[1]), float(g[2])), (float(b[0]), float(b[1]), float(b[2])),
                                getattr(nominal, kind))

    honest = Prediction(accel=combined("accel"), mag=combined("mag"), gyro=combined("gyro"),
                        excitation=pred.excitation, span=pred.span, turn=pred.turn)
    worst = worst_parameter(honest, product.limits()) if product is not None else None
    ratios = [r | {"sd": _finite(float(r["sd"])), "ratio": _finite(float(r["ratio"]))}  # type: ignore[arg-type]
              for r in parameter_ratios(honest, product.limits())] if product is not None else []
    sd = {k: {part: [_finite(v) for v in vals] for part, vals in d.items()} for k, d in pred.as_json().items()}
    return {
        "routine": routine.name, "routine_hash": routine.digest(), **check.model_dump(),
        "static_poses": len(plan.static), "cycle_s": round(plan.cycle_s, 1), "slots": slots,
        "verify_poses": len(routine.verify.poses_deg) if routine.verify is not None else 0,
        "verify_s": round(plan.verify_s, 1),
        "units_per_hour": round(3600.0 * slots / plan.cycle_s, 1) if plan.cycle_s > 0 else None,
        # white noise alone, the diagonal models (as the report's routine would give)
        "predicted_sd": sd,
        "predicted_sd_rel": {k: [_finite(v) for v in p.gain_rel()] for k, p in
                             (("accel", pred.accel), ("mag", pred.mag), ("gyro", pred.gyro))},
        # the combined standard uncertainty u of every parameter, and its budget term by term (gains relative)
        "predicted_u": {k: {"gain_rel": [_finite(v) for v in p.gain_rel()], "bias": [_finite(v) for v in p.bias]}
                        for k, p in (("accel", honest.accel), ("mag", honest.mag), ("gyro", honest.gyro))},
        "predicted_budget": {k: {name: {"gain_rel": [_finite(g / n) for g, n in zip(t[0], getattr(nominal, k),
                                                                                     strict=True)],
                                        "bias": [_finite(v) for v in t[1]]}
                                 for name, t in getattr(budget, k).terms.items()}
                             for k in ("accel", "mag", "gyro")},
        "refused": {k: getattr(budget, k).refused for k in ("accel", "mag", "gyro") if getattr(budget, k).refused},
        "noise": noise.model_dump(),
        "site": None if site is None else {**site.model_dump(mode="json"), "gravity_mps2": round(gravity, 6),
                                           "magnetic_field": field_doc},
        "gravity_mps2": gravity, "inclination_deg": inclination,
        "product": product.name if product is not None else None, "worst": worst,
        # every parameter with a ceiling: its u over the ceiling (None: not predicted, a refused fit)
        "ratios": ratios,
        "excitation": pred.excitation,
    }


def group_problems(problems: list[str]) -> list[str]:
    """``check_routine``'s problems (``WHERE: WHAT``) with the same WHAT said once, with how many poses and
    which steps: a grid outside a range gives one line, not one per pose."""
    groups: dict[str, dict[str, int]] = {}
    for problem in problems:
        where, sep, what = problem.partition(": ")
        if not sep:
            where, what = "", problem
        steps = groups.setdefault(what, {})
        steps[where] = steps.get(where, 0) + 1
    out = []
    for what, steps in groups.items():
        n = sum(steps.values())
        if n == 1:
            where = next(iter(steps))
            out.append(f"{where}: {what}" if where else what)
            continue
        at = ", ".join(w if len(steps) == 1 else f"{w} {k}" for w, k in steps.items())
        out.append(f"{what} (at {n} poses: {at})")
    return out
