"""What ``natnav calibrate`` writes: a table, JSON, a vehicle profile, the localizer's
process noise and a sensor block for hw_sim scenarios (pure text builders)."""

from __future__ import annotations

import math
import re
import tomllib
from typing import Any

import numpy as np

from protocol.vehicle import VehicleProfile, VehicleProfileError, profile_from_dict
from services.calibration.core import QUANTITIES, Calibration, Result
from services.calibration.stats import Estimate


def _fmt(e: Estimate) -> str:
    if not math.isfinite(e.value):
        return "n/a"
    mag = max(abs(e.value), e.se if math.isfinite(e.se) else 0.0, 1e-12)
    digits = max(0, 3 - int(math.floor(math.log10(mag)))) if mag < 1000 else 0
    digits = min(digits, 7)
    s = f"{e.value:.{digits}f}"
    if math.isfinite(e.se):
        s += f" +- {e.se:.{digits}f}"
    return s


def table(cal: Calibration) -> str:
    """A plain-text table: one row per quantity, one column per run and the joint fit."""
    cols = [r.label for r in cal.runs] + (["joint", "spread"] if len(cal.runs) > 1 else [])
    rows = []
    for name, (unit, _) in QUANTITIES.items():
        cells = [_fmt(r.values[name]) for r in cal.runs]
        if len(cal.runs) > 1:
            sp = cal.spread(name)
            cells += [_fmt(cal.joint.values[name]), f"{sp:.4g}" if math.isfinite(sp) else "n/a"]
        rows.append([name + (f" [{unit}]" if unit else ""), *cells])
    widths = [max(len(r[i]) for r in [["quantity", *cols], *rows]) for i in range(len(cols) + 1)]
    line = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w)  # noqa: E731
                                   for i, (c, w) in enumerate(zip(cells, widths, strict=True)))
    return "\n".join([line(["quantity", *cols]), line(["-" * w for w in widths]), *map(line, rows)])


def markdown_table(cal: Calibration) -> str:
    """The table of :func:`table` as GitHub markdown (docs/calibration.md)."""
    cols = [r.label for r in cal.runs] + (["joint", "spread"] if len(cal.runs) > 1 else [])
    out = ["| quantity | unit | " + " | ".join(cols) + " |",
           "|---|---|" + "---:|" * len(cols)]
    for name, (unit, _) in QUANTITIES.items():
        cells = [_fmt(r.values[name]) for r in cal.runs]
        if len(cal.runs) > 1:
            sp = cal.spread(name)
            cells += [_fmt(cal.joint.values[name]), f"{sp:.3g}" if math.isfinite(sp) else "n/a"]
        out.append(f"| `{name}` | {unit} | " + " | ".join(c.replace("+-", "±") for c in cells) + " |")
    return "\n".join(out)


def _clean(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def to_json(cal: Calibration) -> dict[str, Any]:
    """Everything as JSON-ready data: ``runs`` and ``joint`` (name -> {value, se, n}),
    ``spread`` (name -> max - min over runs), ``units`` and the settings."""
    def res(r: Result) -> dict[str, Any]:
        return {"label": r.label,
                "values": {k: {"value": _clean(e.value), "se": _clean(e.se), "n": int(e.n)}
                           for k, e in r.values.items()},
                "steer_reading_poly": [float(c) for c in r.reading_poly]}
    s = cal.settings
    return {
        "runs": [res(r) for r in cal.runs],
        "joint": res(cal.joint),
        "spread": {k: _clean(cal.spread(k)) for k in QUANTITIES},
        "units": {k: u for k, (u, _) in QUANTITIES.items()},
        "settings": {"window_s": s.window_s, "residual_windows_s": list(s.residual_windows_s),
                     "min_speed_mps": s.min_speed_mps, "n_boot": s.n_boot, "seed": s.seed},
    }


def _v(r: Result, name: str, default: float = 0.0) -> float:
    x = r.values[name].value
    return float(x) if math.isfinite(x) else default


def _num(x: float) -> str:
    return f"{x:.6g}"


def sensor_block(cal: Calibration, name: str, source: str) -> str:
    """A hw_sim sensor block (``hw_sim/sensors/<name>.toml`` format, docs/scenarios.md):
    the errors of the real vehicle against its NOMINAL profile, from the joint fit."""
    j = cal.joint
    bias, gain, quad, cubic = (float(c) for c in j.reading_poly)
    se = lambda k: j.values[k].se  # noqa: E731
    lines = [
        f"# Sensor block written by `natnav calibrate` from {source}.",
        "# The errors of the real vehicle against its NOMINAL vehicle profile (what a filter",
        "# that uses the profile as shipped meets), joint fit of all runs; each value's",
        "# bootstrap standard error is in the comment. Format: docs/scenarios.md.",
        "",
        "[sensors]",
        f'name = "{name}"',
        f'description = "calibrated from {source}"',
        "",
        "[encoder]",
        f"# wheel travel scale error (1 / speed_scale - 1; mean slip is in here), +- {se('speed_scale'):.2g}",
        f"scale_error = {_num(1.0 / _v(j, 'speed_scale', 1.0) - 1.0)}",
        f"# white speed noise, m/s, +- {se('speed_noise_mps'):.2g}",
        f"speed_noise_mps = {_num(_v(j, 'speed_noise_mps'))}",
        f"# slip left after the scale: Gauss-Markov std, +- {se('slip_std'):.2g}",
        f"slip_std = {_num(_v(j, 'slip_std'))}",
        f"# and its correlation time, s, +- {se('slip_tau_s'):.2g}",
        f"slip_tau_s = {_num(_v(j, 'slip_tau_s'))}",
        "",
        "[steering]",
        "# reading = bias + (1 + gain_error) g + quadratic g^2 + cubic g^3 + drift + noise",
        f"bias_rad = {_num(bias)}",
        f"gain_error = {_num(gain - 1.0)}",
        f"quadratic_per_rad = {_num(quad)}",
        f"cubic_per_rad2 = {_num(cubic)}",
        f"# white LVDT noise, rad, +- {se('steer_noise_rad'):.2g}",
        f"noise_rad = {_num(_v(j, 'steer_noise_rad'))}",
        f"# slow steering error left after the fit, rad, +- {se('steer_drift_std_rad'):.2g}",
        f"drift_std_rad = {_num(_v(j, 'steer_drift_std_rad'))}",
        f"drift_tau_s = {_num(_v(j, 'steer_drift_tau_s', 1.0))}",
        "",
        "[laser]",
        f"# range noise, m, +- {se('range_noise_m'):.2g}",
        f"range_noise_m = {_num(_v(j, 'range_noise_m', 0.01))}",
        f"# dropouts on a surface, +- {se('dropout_prob'):.2g}",
        f"dropout_prob = {_num(_v(j, 'dropout_prob'))}",
        f"# blended beams at an edge, +- {se('mixed_pixel_prob'):.2g}",
        f"mixed_pixel_prob = {_num(min(1.0, _v(j, 'mixed_pixel_prob')))}",
        "",
        "[gps]",
        f"# white noise per axis, m, +- {se('gps_noise_m'):.2g}",
        f"noise_m = {_num(_v(j, 'gps_noise_m', 0.015))}",
        "",
    ]
    return "\n".join(lines)


def localizer_noise(cal: Calibration, source: str) -> str:
    """The localizer's process noise (``LocalizerConfig.process_noise``) for a filter that
    uses the calibrated vehicle profile: the white-noise equivalents of what the fit
    leaves, as a config file of the localizer service (``natnav localizer --config``,
    ``natnav eval acfr --set``: the keys of ``natnav localizer --help``)."""
    j = cal.joint
    return "\n".join([
        f"# Localizer process noise written by `natnav calibrate` from {source}, for a",
        "# filter that uses the calibrated vehicle profile written next to this file",
        "# (give it as vehicle_profile / --vehicle-profile). White-noise equivalents",
        "# (spectral density / noise_ref_period_s) of the slip and steering error the fit",
        "# leaves; docs/calibration.md says how. Use: natnav localizer --config THIS_FILE",
        "[localizer]",
        f"speed_std_mps = {_num(max(_v(j, 'speed_noise_mps'), 1e-3))}",
        f"speed_scale_std = {_num(_v(j, 'filter_speed_scale_std'))}",
        f"steer_std_deg = {_num(math.degrees(_v(j, 'filter_steer_std_rad')))}",
        f"noise_ref_period_s = {_num(cal.settings.filter_ref_period_s)}",
        "",
    ])


def profile_steering(profile: VehicleProfile, theta: np.ndarray) -> dict[str, float]:
    """Profile steering keys ``gain, offset_rad, quadratic_per_rad, cubic_per_rad2`` that
    decode a raw count to the calibrated angle ``c0 + c1 r + c2 r^2 + c3 r^3`` (r = the
    nominal decode), for a profile whose angle is ``l + q l^2 + c l^3`` with
    ``l = gain (raw - centre) rad_per_count + offset``."""
    from scipy.optimize import least_squares

    x = np.linspace(-1.0, 1.0, 81) * profile.steer_limit_rad / profile.steer_gain  # (raw-c)*rpc
    r = profile.steer_gain * x + profile.steer_offset_rad
    target = theta[1] + theta[2] * r + theta[3] * r * r + theta[4] * r**3

    def f(p: np.ndarray) -> np.ndarray:
        lin = p[0] * x + p[1]
        return np.asarray(lin + p[2] * lin**2 + p[3] * lin**3 - target)

    p0 = np.array([profile.steer_gain * theta[2], profile.steer_offset_rad + theta[1], theta[3], theta[4]])
    p = least_squares(f, p0).x
    return {"gain": float(p[0]), "offset_rad": float(p[1]),
            "quadratic_per_rad": float(p[2]), "cubic_per_rad2": float(p[3])}


def _set_key(text: str, section: str, key: str, value: str, comment: str = "") -> str:
    """Replace ``key = ...`` in ``[section]`` of a TOML text (or add it at the section end)."""
    m = re.search(rf"^\[{re.escape(section)}\]\s*$", text, flags=re.M)
    if m is None:
        return text + f"\n[{section}]\n{key} = {value}\n"
    nxt = re.search(r"^\[", text[m.end():], flags=re.M)
    end = m.end() + (nxt.start() if nxt else len(text) - m.end())
    body = text[m.end():end]
    pat = re.compile(rf"^{re.escape(key)}\s*=.*$", flags=re.M)
    if pat.search(body):
        body = pat.sub(f"{key} = {value}", body, count=1)
    else:
        add = (f"# {comment}\n" if comment else "") + f"{key} = {value}\n"
        body = body.rstrip("\n") + "\n" + add + ("\n" if nxt else "")
    return text[:m.end()] + body + text[end:]


def calibrated_profile(profile_text: str, profile: VehicleProfile, cal: Calibration,
                       source: str) -> str:
    """The nominal profile's TOML text with the calibrated values (joint fit) put in.

    The steering nonlinearity (``steering.quadratic_per_rad``, ``cubic_per_rad2``) and
    the laser and GPS time offsets onto the odometry's clock (``laser.time_offset_s``,
    ``gps.time_offset_s``) are written as keys when the profile loader knows them, else
    as comments (the file must always load).
    """
    j = cal.joint
    k = _v(j, "speed_scale", 1.0)
    text = (f"# Calibrated by `natnav calibrate` from {source} (joint fit of all runs):\n"
            "# wheel scale, steering calibration and timing; see docs/calibration.md.\n"
            + profile_text)
    text = _set_key(text, "vehicle", "name", f'"{profile.name}_calibrated"')
    corr = 1.0 - k * (1.0 - profile.speed_correction)
    text = _set_key(text, "wheel_encoder", "speed_correction", _num(corr))
    text = _set_key(text, "wheel_encoder", "ticks_per_m", _num(profile.ticks_per_m / k))
    steer = profile_steering(profile, j.theta)
    text = _set_key(text, "steering", "gain", _num(steer["gain"]))
    text = _set_key(text, "steering", "offset_rad", _num(steer["offset_rad"]))
    optional = [("steering", "quadratic_per_rad", steer["quadratic_per_rad"],
                 "calibrated: true angle = l + quadratic l^2 + cubic l^3 (l: the linear value)"),
                ("steering", "cubic_per_rad2", steer["cubic_per_rad2"], "")]
    off = j.values["laser_time_offset_s"]
    if math.isfinite(off.value):
        optional.append(("laser", "time_offset_s", off.value,
                         "add to a scan stamp to get odometry time, s"))
    gps = j.values["odom_time_offset_s"]
    if math.isfinite(gps.value):
        # both offsets or neither: the laser's alone pairs scans on the odometry clock
        # with GPS fixes on the GPS clock (map building, scoring)
        optional.append(("gps", "time_offset_s", -gps.value,
                         "add to a GPS fix stamp to get odometry time, s"))
    for section, key, value, comment in optional:
        trial = _set_key(text, section, key, _num(value), comment)
        try:
            profile_from_dict(tomllib.loads(trial))
            text = trial
        except VehicleProfileError:
            text += f"# {section}.{key} = {_num(value)}  (not a key this profile format knows yet)\n"
    return text
