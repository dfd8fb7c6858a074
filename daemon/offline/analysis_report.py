"""The markdown report of ``ftbridge analyze``: what was found, how sure, what to do.

Written for the cell engineer, from :meth:`ftbridge.estimator.analysis.Analysis.report`'s
content: the error before and after, each effect with its parameters, evidence and a
concrete recommendation, what stays unexplained, and how the numbers were measured.
"""

from __future__ import annotations

import math

import numpy as np

from ftbridge.estimator.analysis import Analysis, FoundEffect
from ftbridge.estimator.effects_model import WINDOW_S
from ftbridge.estimator.static_drift import (
    COLLINEAR_RHO,
    SIGNIFICANT_SIGMA,
    START_S,
    HoldAnalysis,
    LinearDrift,
)

_CHANNELS = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")


def _worst_channel(values: list[float]) -> tuple[str, float]:
    i = int(np.argmax(np.abs(values)))
    return _CHANNELS[i], float(values[i])


def _num(params: dict[str, object], key: str) -> float:
    return float(np.asarray(params[key], dtype=np.float64))


def _vec(params: dict[str, object], key: str) -> list[float]:
    return [float(v) for v in np.asarray(params[key], dtype=np.float64).reshape(-1)]


def _unit(channel: str) -> str:
    return "N" if channel.startswith("F") else "N*m"


def advice(effect: FoundEffect, tolerance_N: float) -> str:
    """What to do about an effect, in one or two sentences.

    ``tolerance_N`` is the force error to stay under (the final error RMS).
    """
    p = effect.params
    if effect.name == "time_offset":
        ms = 1e3 * _num(p, "offset_s")
        late = "late" if ms > 0 else "early"
        return (
            f"The pose stream's time stamps are {abs(ms):.1f} ms {late} against the force "
            "stream. Keep this calibration in use (the daemon then evaluates each pose "
            "that much later), or fix the latency at its source (tracker/robot clock sync)."
        )
    if effect.name == "bias_drift":
        rates = _vec(p, "rate")
        channel, rate = _worst_channel(rates[:3])
        if p.get("per") == "K":
            kelvin = tolerance_N / max(abs(rate), 1e-12)
            return (
                f"The zero offsets move with the sensor temperature, worst {channel} by "
                f"{rate:+.3f} N/K. Warm the sensor up before taring until temp_c changes by "
                f"less than {kelvin:.2f} K (typically 20 minutes or more after power-up). "
                "The daemon corrects the offsets by temperature only with a sensor that "
                "reports one: over CANopen (0x2080 sub 7) it does when this calibration is in "
                "use; the Net F/T (RDT over Ethernet, and CAN) sends no temperature, so there "
                "the drift stays in the compensated wrench: warm up and re-tare."
            )
        seconds = tolerance_N / max(abs(rate), 1e-12)
        every = f"{seconds / 60.0:.1f} minutes" if seconds >= 60.0 else f"{seconds:.0f} s"
        return (
            f"The zero offsets drift with time, worst {channel} by {60 * rate:+.3f} N per "
            f"minute. Re-tare every {every} to keep the drift under {tolerance_N:.2f} N (the "
            "error left after this analysis), or keep this calibration in use: the daemon "
            "corrects the drift, counted from when the calibration or a tare was put in use."
        )
    if effect.name == "inertial":
        return (
            f"The payload's inertia shows under acceleration (mass {_num(p, 'mass_kg'):.2f} kg)"
            ". Measure forces while the tool moves slowly or at constant speed, or keep this "
            "calibration in use: the daemon subtracts the inertial wrench from the pose's "
            "derivatives."
        )
    if effect.name == "gravity_tilt":
        a, b = _vec(p, "deg")
        return (
            f"Gravity is tilted by {a:+.4f} / {b:+.4f} deg (about X / Y) against the pose "
            "frame's nominal axis. Re-level the tracker, or keep this calibration in use "
            "(the daemon uses the identified gravity direction)."
        )
    if effect.name == "sensor_gain":
        C = np.asarray(p["matrix"])
        worst = float(np.max(np.abs(C - np.eye(6))))
        return (
            f"The sensor's calibration matrix is off by up to {100 * worst:.2f} % (gain and "
            "crosstalk). Have the sensor recalibrated, or keep this calibration in use (the "
            "daemon corrects the reading by the identified gain)."
        )
    if effect.name == "creep":
        tau = _num(p, "tau_s")
        return (
            f"The sensor creeps by {100 * _num(p, 'fraction'):.2f} % of every load change "
            f"with a time constant of {tau:.1f} s. After a re-orientation wait "
            f"{3 * tau:.0f} s (3 tau) before taring or measuring, or keep this calibration in "
            "use (the daemon tracks the creep state)."
        )
    if effect.name == "signal_filter":
        tau = _num(p, "tau_s")
        return (
            f"The wrench stream passes a first-order low-pass filter (tau {1e3 * tau:.0f} ms, "
            f"cut-off {1.0 / (2.0 * math.pi * tau):.2f} Hz) before it is recorded: check the "
            "sensor's, interface box's or logger's filter setting. Forces faster than the "
            "cut-off are attenuated; keep this calibration in use so that the model's load "
            "is filtered alike, or record unfiltered."
        )
    if effect.name == "cable":
        return (
            "A cable or hose pulls on the tool with a force that depends on where the tool "
            f"is (stiffness up to {float(np.max(np.abs(np.asarray(p['stiffness_N_per_m'])))):.0f}"
            " N/m): dress it so that it hangs free, or keep this calibration in use (the "
            "daemon subtracts the modelled pull, given the sensor position)."
        )
    raise ValueError(f"unknown effect {effect.name!r}")


def _format_params(effect: FoundEffect) -> str:
    p, s = effect.params, effect.std
    if effect.name == "time_offset":
        return f"offset {1e3 * _num(p, 'offset_s'):.2f} +- {1e3 * _num(s, 'offset_s'):.2f} ms"
    if effect.name == "bias_drift":
        per = "K" if p.get("per") == "K" else "s"
        values = ", ".join(f"{v:+.4g}" for v in _vec(p, "rate"))
        return f"rate ({values}) N or N*m per {per}"
    if effect.name == "inertial":
        J = np.asarray(p["inertia_kgm2"])
        return (
            f"mass {_num(p, 'mass_kg'):.2f} +- {_num(s, 'mass_kg'):.2f} kg, inertia diagonal "
            f"({', '.join(f'{v:.3f}' for v in np.diag(J))}) kg*m^2"
        )
    if effect.name == "gravity_tilt":
        a, b = _vec(p, "deg")
        sa, sb = _vec(s, "deg")
        return f"tilt {a:+.4f} +- {sa:.4f} deg about X, {b:+.4f} +- {sb:.4f} deg about Y"
    if effect.name == "sensor_gain":
        C = np.asarray(p["matrix"])
        form = "full, cross-talk included" if p.get("form") == "full" else "diagonal"
        return f"gain diagonal ({', '.join(f'{v:.4f}' for v in np.diag(C))}), {form} form"
    if effect.name == "signal_filter":
        return f"tau {1e3 * _num(p, 'tau_s'):.1f} +- {1e3 * _num(s, 'tau_s'):.1f} ms"
    if effect.name == "cable":
        K = np.asarray(p["stiffness_N_per_m"])
        return (
            f"pull ({', '.join(f'{v:+.2f}' for v in _vec(p, 'pull_N'))}) N, stiffness "
            f"diagonal ({', '.join(f'{v:.1f}' for v in np.diag(K))}) N/m, attached at "
            f"({', '.join(f'{1e3 * v:+.0f}' for v in _vec(p, 'attach_m'))}) mm"
        )
    if effect.name == "creep":
        return (
            f"tau {_num(p, 'tau_s'):.2f} +- {_num(s, 'tau_s'):.2f} s, fraction "
            f"{_num(p, 'fraction'):.5f} +- {_num(s, 'fraction'):.5f}"
        )
    return str(p)


def _correlation_note(effect: FoundEffect) -> str:
    if not effect.correlations:
        return ""
    worst = max(effect.correlations, key=lambda c: abs(float(str(c["rho"]))))
    return (
        f"; the estimates are correlated, most {worst['param']} with {worst['with']} "
        f"(rho {float(str(worst['rho'])):+.2f})"
    )


def markdown_report(analysis: Analysis, *, fit_name: str, check_name: str | None) -> str:
    """The report as markdown text."""
    base, final = analysis.baseline.metric, analysis.final.metric
    where = (
        f"the check session `{check_name}` (a later session; both models applied unchanged)"
        if check_name is not None
        else f"held-out blocks of `{fit_name}` (each fifth of the session predicted by the "
        "models refitted on the other four)"
    )
    lines = [
        f"# Residual analysis of `{fit_name}`",
        "",
        "## Summary",
        "",
    ]
    if analysis.effects:
        names = ", ".join(f"`{e.name}`" for e in analysis.effects)
        lines.append(f"Found beyond the paper's model: {names}.")
    else:
        lines.append("The paper's model explains the data: no effect from the library was found.")
    if analysis.unexplained:
        lines.append("Some structure is left that no library effect explains (see *Unexplained*).")
    lines += [
        "",
        f"Error of the compensated wrench, {WINDOW_S * 1e3:.0f} ms window means against zero, "
        f"on {where}:",
        "",
        "| model | force RMS (N) | force max (N) | torque RMS (N*m) | torque max (N*m) |",
        "|---|---|---|---|---|",
    ]
    for stage in analysis.stages:
        m = stage.metric
        label = "baseline (paper's model)" if stage.label == "baseline" else f"+ {stage.label}"
        lines.append(
            f"| {label} | {m.force_rms:.4f} | {m.force_max:.4f} | {m.torque_rms:.5f} | "
            f"{m.torque_max:.5f} |"
        )
    if base.force_rms > 0 and base.torque_rms > 0:
        lines += [
            "",
            f"Force RMS {base.force_rms:.4f} -> {final.force_rms:.4f} N "
            f"({100 * (1 - final.force_rms / base.force_rms):.0f} % lower), torque RMS "
            f"{base.torque_rms:.5f} -> {final.torque_rms:.5f} N*m "
            f"({100 * (1 - final.torque_rms / base.torque_rms):.0f} % lower).",
        ]
    sigma = analysis.sigma
    noise_f = math.sqrt(float(np.sum(sigma[:3] ** 2)))
    noise_m = math.sqrt(float(np.sum(sigma[3:] ** 2)))
    lines += [
        f"The sensor noise alone, estimated from neighbouring windows, would give about "
        f"{noise_f:.4f} N and {noise_m:.5f} N*m RMS.",
        "",
    ]
    if analysis.effects:
        lines += ["## Effects found", ""]
        for e in analysis.effects:
            lines += [
                f"### `{e.name}`",
                "",
                f"- Parameters: {_format_params(e)} (one-sigma errors of the joint fit)"
                + _correlation_note(e)
                + ".",
                f"- How sure: {e.evidence}; on the evaluation data the force RMS fell by "
                f"{e.error_drop:.4f} N and the torque RMS by {e.torque_error_drop:.5f} N*m "
                "when it was added.",
                f"- What to do: {advice(e, max(final.force_rms, 1e-3))}",
                "",
            ]
    if analysis.unexplained:
        lines += ["## Unexplained", ""]
        for u in analysis.unexplained:
            explained = ", ".join(
                f"{c} {v:.3g} {_unit(c)}" for c, v in zip(_CHANNELS, u.explained, strict=True)
            )
            lines.append(
                f"- The residual still correlates with **{u.correlates_with}**: regressing it "
                f"out lowers the out-of-sample error by {100 * u.strength:.0f} % "
                f"(RMS explained: {explained})."
            )
        lines += [
            "",
            "What to do: look for a physical cause the library does not model -- a cable or "
            "hose pulling on the tool (pose-dependent), a loose mount, a vibrating part (a "
            "frequency), a contact -- and remove it, or record a session that isolates it.",
            "",
        ]
    if analysis.implausible:
        lines += ["## Implausible fits (not findings)", ""]
        for i in analysis.implausible:
            lines.append(
                f"- `{i.name}` would have fitted, but {i.verdict.why}. Likelier: "
                f"{i.verdict.likelier}."
            )
        lines.append("")
    white = analysis.whiteness_after
    lines += [
        "## How this was measured",
        "",
        f"- {len(analysis.data)} windows of {WINDOW_S * 1e3:.0f} ms from the fit session "
        f"(poses from the {analysis.pose_source}; {analysis.data.skipped_windows} windows "
        "without F/T rows or pose left out).",
        "- Baseline: weight, centre of gravity and zero offsets (the paper's model) by least "
        "squares on all windows.",
        "- Each library effect was tried in turn; one is taken only if it lowers the blocked "
        f"5-fold cross-validated error (contiguous blocks of time) by at least "
        f"{100 * analysis.min_gain:.0f} % and lowers BIC; then all parameters are refitted "
        "jointly and the next round starts.",
        f"- Final residual: {'white' if white.white else 'not white'} by the Ljung-Box test "
        f"(Q up to {float(np.max(white.ljung_box)):.0f}, limit 29.6), whitened RMS "
        f"{float(np.max(white.rms)):.2f} at most (1 = noise only).",
    ]
    for note in analysis.assumptions:
        lines.append(f"- Note: {note}.")
    return "\n".join(lines) + "\n"


def _rates(fit: LinearDrift, term: str) -> str:
    unit = "h" if term == "time" else "K"
    rate, std = fit.rate(term), fit.rate_std(term)
    return ", ".join(
        f"{c} {r:+.4g} +- {e:.2g} {_unit(c)}/{unit}"
        for c, r, e in zip(_CHANNELS, rate, std, strict=True)
    )


def hold_markdown_report(analysis: HoldAnalysis, *, fit_name: str) -> str:
    """The markdown report of a static hold: the drift, how sure, what to do."""
    h, b, a = analysis.hold, analysis.before, analysis.after
    lines = [
        f"# Drift of the static hold `{fit_name}`",
        "",
        f"{analysis.duration_s / 3600.0:.2f} h of one pose ({h.ft_rows} F/T rows every "
        f"{analysis.sample_period_s:.3g} s; the poses within {h.rotation_spread_deg:.3g} deg "
        f"and {1e3 * h.translation_spread_m:.3g} mm of each other).",
        "",
        "## Payload",
        "",
        "Not identified: at one pose the payload's gravity load is a constant, which cannot "
        "be told from the zero offsets. Weight and centre of gravity need several "
        "orientations (`ftbridge calibrate`, or a moving session).",
        "",
        "## Drift",
        "",
    ]
    fit = analysis.reported
    if analysis.separable is False:
        lines += [
            f"Time and temperature cannot be separated here (their estimates correlate "
            f"beyond {COLLINEAR_RHO}): the drift is either",
            "",
            f"- per hour: {_rates(analysis.alternatives['time'], 'time')}, or",
            f"- per kelvin: {_rates(analysis.alternatives['temperature'], 'temperature')}.",
            "",
            "Record a hold in which the temperature rises and falls to tell them apart.",
        ]
    else:
        for term in fit.terms:
            lines.append(f"- per {'hour' if term == 'time' else 'kelvin'}: {_rates(fit, term)}")
        if fit.term_correlation is not None:
            lines.append(
                f"- correlation of the time and temperature estimates: {fit.term_correlation:+.2f}"
            )
    lines += [
        "",
        "Standard errors from the residual, inflated by its autocorrelation time "
        f"({', '.join(f'{v:.0f}' for v in fit.tau_int)} rows per channel): drift residuals "
        f"are not white. A rate counts beyond {SIGNIFICANT_SIGMA:.0f} of them.",
        "",
        "| error | force RMS (N) | torque RMS (N*m) |",
        "|---|---|---|",
        f"| about the start value (mean of the first {START_S:.0f} s) | {b.force_rms:.4f} | "
        f"{b.torque_rms:.5f} |",
        f"| drift removed | {a.force_rms:.4f} | {a.torque_rms:.5f} |",
    ]
    if analysis.after_calibration is not None:
        c = analysis.after_calibration
        lines.append(
            f"| with the calibration's single term | {c.force_rms:.4f} | {c.torque_rms:.5f} |"
        )
    held = analysis.held_out
    hb, ha = held["before"], held["after"]
    assert isinstance(hb, dict)
    assert isinstance(ha, dict)
    noise_f = math.sqrt(float(np.sum(analysis.sigma[:3] ** 2)))
    noise_m = math.sqrt(float(np.sum(analysis.sigma[3:] ** 2)))
    lines += [
        f"| last fifth, predicted from the first four | {float(ha['force_rms']):.4f} | "
        f"{float(ha['torque_rms']):.5f} |",
        f"| last fifth, about the start value | {float(hb['force_rms']):.4f} | "
        f"{float(hb['torque_rms']):.5f} |",
        "",
        f"The white noise alone (from successive differences) is {noise_f:.4f} N and "
        f"{noise_m:.5f} N*m.",
        "",
        "## What to do",
        "",
    ]
    effects = analysis.calibration_effects()
    if effects:
        per = effects["bias_drift"]["per"]
        lines.append(
            f"`--calibration cal.json` puts the drift as the `bias_drift` effect per {per} "
            "into cal.json, a calibration written before from a multi-pose session (the "
            "hold gives no payload); the daemon then corrects the drift, counted from when "
            "the calibration or a tare is put in use."
        )
    elif analysis.implausible:
        for i in analysis.implausible:
            lines.append(f"- Implausible {i['term']} drift: {i['why']}. Likelier: {i['likelier']}.")
    else:
        lines.append("No drift beyond its errors: taring once is enough for this sensor.")
    if analysis.unexplained:
        lines += ["", "## Unexplained", ""]
        for u in analysis.unexplained:
            explained = ", ".join(
                f"{c} {v:.3g} {_unit(c)}" for c, v in zip(_CHANNELS, u.explained, strict=True)
            )
            lines.append(
                f"- **{u.correlates_with}**: lowers the residual RMS by {100 * u.strength:.0f} % "
                f"(RMS explained: {explained})."
            )
    lines += ["", "## Notes", ""]
    lines += [f"- {n}." for n in analysis.notes]
    return "\n".join(lines) + "\n"
