"""Study outputs: ``results.json``, figures in the style of the paper's Figures 1-4, ``REPORT.md``.

The report sets each claim of Wright et al. 2022 (Sections 5.1-5.4) beside the
figure measured here and judges it by an explicit, stated rule, so that a reader
can see at once which claims this run reproduces and by how much.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from hil import earth
from hil.study.montecarlo import CaseResult

MINUTE = 60.0


def schuler_period_s(lat_rad: float, h: float) -> float:
    """Schuler period (s) at latitude ``lat_rad`` and height ``h`` (m): 2 pi sqrt(R / g), R = sqrt(R_N R_E) + h."""
    rn, re = earth.radii(lat_rad)
    return float(2 * np.pi * np.sqrt((np.sqrt(rn * re) + h) / earth.gravity(lat_rad, h)))


def _config(c) -> dict:
    nav = dataclasses.asdict(c.case.navigator)
    ca = dataclasses.asdict(c.case.cold_atom) if c.case.cold_atom is not None else None
    return {"navigator": nav, "cold_atom": ca}


def results_json(results: dict[str, CaseResult], meta: dict) -> dict:
    """The ``results.json`` document."""
    cases = []
    for name, r in results.items():
        m = r.mean
        cases.append({
            "name": name, "label": r.case.label, "realisations": int(r.errors.shape[0]),
            "duration_s": float(r.t_s[-1]) if len(r.t_s) else 0.0,
            "final_mean_horizontal_error_m": float(m[-1]),
            "max_mean_horizontal_error_m": float(m.max()),
            "final_horizontal_error_std_m": float(r.errors[:, -1].std()),
            "counters_realisation_0": r.counters,
            "config": _config(r)})
    return {"meta": meta, "cases": cases}


def _plot(ax, results, names, styles):
    for name, style in zip(names, styles):
        if name in results:
            r = results[name]
            ax.plot(r.t_s / MINUTE, r.mean, style, label=r.case.label or name, lw=1.4)
    ax.set_xlabel("time (min)")
    ax.set_ylabel("mean horizontal error (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


FIGURES = {
    "fig2_calibration.png": ("Fig. 2: online calibration with a perfect cold-atom sensor",
                             ["uncalibrated", "calibrated_perfect", "gyro_only", "accel_only"],
                             ["b-", "r-", "m--", "g:"]),
    "fig3_misalignment.png": ("Fig. 3: misaligned cold-atom sensor",
                              ["uncalibrated", "calibrated_perfect", "misalign_0.005deg", "misalign_0.01deg",
                               "misalign_0.02deg"], ["b-", "r-", "r--", "r:", "r-."]),
    "fig4_gyro_noise.png": ("Fig. 4: noisy cold-atom gyroscope (misalignment 0.005 deg)",
                            ["uncalibrated", "misalign_0.005deg", "gyro_noise_0.05urad", "gyro_noise_0.10urad",
                             "gyro_noise_0.20urad"], ["b-", "r-", "r--", "r:", "r-."]),
    "fig5_duty_cycle.png": ("Section 5.4: duty cycle at 2 Hz",
                            ["uncalibrated", "duty_0.3", "duty_0.4", "duty_0.5"], ["b-", "r:", "r--", "r-"]),
    "fig6_frequency.png": ("Section 5.4: measurement frequency at duty 0.5",
                           ["uncalibrated", "freq_0.5hz", "freq_1hz", "freq_2hz", "freq_4hz", "freq_5hz"],
                           ["b-", "c:", "c--", "r-", "m--", "m-"]),
}


def plots(results: dict[str, CaseResult], flight, out: Path) -> list[str]:
    """Write the PNG figures; returns their file names."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    written = []
    # Figure 1: the route and one realisation's tracks, with its north/east errors.
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 5))
    t = np.linspace(0.0, flight.duration_s, 600)
    st = flight.trajectory.state(t)
    ax.plot(np.degrees(st["lon"]), np.degrees(st["lat"]), "k-", lw=2, label="true trajectory")
    for name, style in (("uncalibrated", "b-"), ("calibrated_perfect", "r-")):
        if name in results:
            r = results[name]
            ax.plot(np.degrees(r.track_lon), np.degrees(r.track_lat), style, lw=1, label=f"{name} (realisation 0)")
            truth = flight.truth_at(np.round(r.t_s * 1e9).astype(np.int64))
            rn, re = earth.radii(truth["lat"])
            dn = (r.track_lat - truth["lat"]) * (rn + truth["h"])
            de = (r.track_lon - truth["lon"]) * (re + truth["h"]) * np.cos(truth["lat"])
            ax2.plot(de, dn, style, lw=1, label=name)
    ax.set_xlabel("longitude (deg)")
    ax.set_ylabel("latitude (deg)")
    ax.set_title("Fig. 1: Brighton - Edinburgh")
    ax.legend(fontsize=8)
    ax2.set_xlabel("east error (m)")
    ax2.set_ylabel("north error (m)")
    ax2.set_title("position error of realisation 0")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "fig1_trajectory.png", dpi=110)
    plt.close(fig)
    written.append("fig1_trajectory.png")
    for fname, (title, names, styles) in FIGURES.items():
        fig, ax = plt.subplots(figsize=(7, 4.5))
        _plot(ax, results, names, styles)
        ax.set_title(title)
        fig.tight_layout()
        fig.savefig(out / fname, dpi=110)
        plt.close(fig)
        written.append(fname)
    matrix = [n for n in results if n.startswith("matrix/")]
    if matrix:
        fig, ax = plt.subplots(figsize=(8, 5))
        for n in matrix:
            r = results[n]
            ax.plot(r.t_s / MINUTE, r.mean, "--" if "uncalibrated" in n else "-", label=n[7:], lw=1.2)
        ax.set_xlabel("time (min)")
        ax.set_ylabel("mean horizontal error (m)")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        ax.set_title("Noise convention x calibration mode")
        fig.tight_layout()
        fig.savefig(out / "fig7_conventions.png", dpi=110)
        plt.close(fig)
        written.append("fig7_conventions.png")
    return written


def _final(results, name):
    return float(results[name].mean[-1]) if name in results else float("nan")


def claims(results: dict[str, CaseResult]) -> list[tuple[str, str, str, str]]:
    """(claim, measured, rule, verdict) for each claim of the paper that the cases test."""
    f = lambda n: _final(results, n)  # noqa: E731
    rows = []
    unc, perf = f("uncalibrated"), f("calibrated_perfect")
    ratio = unc / perf
    rows.append(("5.1: calibration with a perfect cold-atom sensor cuts the drift by a factor of about two",
                 f"final mean error {unc:.0f} m -> {perf:.0f} m, factor {ratio:.2f}",
                 "factor within 1.5-3", "reproduced" if 1.5 <= ratio <= 3.0 else "differs"))
    g, a = f("gyro_only"), f("accel_only")
    ok = abs(g - perf) <= 0.25 * perf and abs(a - unc) <= 0.15 * unc
    rows.append(("5.1: the benefit comes from the gyroscopes; calibrating accelerometers only has little effect",
                 f"gyro only {g:.0f} m, accel only {a:.0f} m (perfect {perf:.0f} m, uncalibrated {unc:.0f} m)",
                 "gyro-only within 25 % of full calibration, accel-only within 15 % of uncalibrated",
                 "reproduced" if ok else "differs"))
    m1, m2, m3 = f("misalign_0.005deg"), f("misalign_0.01deg"), f("misalign_0.02deg")
    rows.append(("5.2: misalignment up to 0.005 deg deviates little from the perfect case",
                 f"{m1:.0f} m vs perfect {perf:.0f} m", "within 25 % of the perfect case",
                 "reproduced" if abs(m1 - perf) <= 0.25 * perf else "differs"))
    mx = lambda n: float(results[n].mean.max()) if n in results else float("nan")  # noqa: E731
    p2, p3, pu, pp = mx("misalign_0.01deg"), mx("misalign_0.02deg"), mx("uncalibrated"), mx("calibrated_perfect")
    rows.append(("5.2: above 0.01 deg the error grows significantly, and well above it is worse than uncalibrated",
                 f"largest mean error over the flight: 0.01 deg {p2:.0f} m, 0.02 deg {p3:.0f} m, perfect {pp:.0f} m, "
                 f"uncalibrated {pu:.0f} m (final: {m2:.0f}, {m3:.0f}, {perf:.0f}, {unc:.0f} m)",
                 "largest mean error (the paper's Figure 3 compares curves): 0.01 deg at least 25 % above perfect, "
                 "0.02 deg above uncalibrated",
                 "reproduced" if p2 >= 1.25 * pp and p3 > pu else "differs"))
    n1, n2, n3 = f("gyro_noise_0.05urad"), f("gyro_noise_0.10urad"), f("gyro_noise_0.20urad")
    ok = abs(n1 - m1) <= 0.15 * m1 and abs(n2 - m1) <= 0.15 * m1 and n3 >= 1.25 * m1
    rows.append(("5.3: cold-atom gyro noise up to 0.10 urad/s degrades little; 0.20 urad/s increases the error significantly",
                 f"0.05: {n1:.0f} m, 0.10: {n2:.0f} m, 0.20: {n3:.0f} m (noise-free, misaligned: {m1:.0f} m)",
                 "0.05 and 0.10 within 15 % of noise-free; 0.20 at least 25 % above",
                 "reproduced" if ok else "differs"))
    d3, d4, d5 = f("duty_0.3"), f("duty_0.4"), f("duty_0.5")
    ok = d3 >= 1.25 * d5 and abs(d4 - d5) <= 0.25 * d5
    rows.append(("5.4: duty cycles above 0.4 give a stable calibration; below 0.3 it struggles",
                 f"duty 0.3: {d3:.0f} m, 0.4: {d4:.0f} m, 0.5: {d5:.0f} m",
                 "0.3 at least 25 % above 0.5; 0.4 within 25 % of 0.5", "reproduced" if ok else "differs"))
    lo = [f("freq_0.5hz"), f("freq_1hz"), f("freq_2hz")]
    hi = [f("freq_4hz"), f("freq_5hz")]
    ok = (max(lo) - min(lo)) <= 0.2 * lo[2] and max(hi) <= 0.8 * lo[2]
    rows.append(("5.4: 0.5-2 Hz changes little; 4-5 Hz improves the calibration significantly",
                 "0.5/1/2 Hz: " + "/".join(f"{x:.0f}" for x in lo) + " m; 4/5 Hz: " + "/".join(f"{x:.0f}" for x in hi) + " m",
                 "0.5-2 Hz spread within 20 % of 2 Hz; 4 and 5 Hz at least 20 % below 2 Hz",
                 "reproduced" if ok else "differs"))
    return rows


EST = "estimator/"


def estimator_rows(results: dict[str, CaseResult]) -> list[tuple[str, str, str, str]]:
    """(claim, measured, rule, verdict): Section 5.2's misalignment against the ``ekf`` calibration
    (:mod:`hil.estimator`) and issue 12's goals; empty when the run has no estimator cases."""
    if not any(n.startswith(EST) for n in results):
        return []
    f = lambda n: _final(results, EST + n)  # noqa: E731
    mx = lambda n: float(results[EST + n].mean.max()) if EST + n in results else float("nan")  # noqa: E731
    rows = []
    a_f, a_m = f("manoeuvre/ekf/aligned"), mx("manoeuvre/ekf/aligned")
    m_f, m_m = f("manoeuvre/ekf/misalign_0.02deg"), mx("manoeuvre/ekf/misalign_0.02deg")
    b_m = mx("manoeuvre/both/misalign_0.02deg")
    ok = m_f <= 1.25 * a_f and m_m <= 1.25 * a_m
    rows.append(("5.2 beyond the paper: with a calibration manoeuvre, the estimator at 0.02 deg is within 25 % of the "
                 "aligned case (final and largest mean error)",
                 f"ekf 0.02 deg: final {m_f:.0f} m, largest {m_m:.0f} m; aligned {a_f:.0f} / {a_m:.0f} m "
                 f"(ratios {m_f / a_f:.2f}, {m_m / a_m:.2f}); the paper's both at 0.02 deg: largest {b_m:.0f} m",
                 "both ratios at most 1.25", "met" if ok else "not met"))
    t_m, u_m = mx("manoeuvre/ekf/misalign_0.1deg"), mx("manoeuvre/none/uncalibrated")
    rows.append(("5.2 beyond the paper: at 0.1 deg the estimator stays below the uncalibrated navigator",
                 f"ekf 0.1 deg: largest {t_m:.0f} m; uncalibrated {u_m:.0f} m", "largest mean error below uncalibrated",
                 "met" if t_m < u_m else "not met"))
    s_e, s_u = mx("straight/ekf/misalign_0.02deg"), float(results["uncalibrated"].mean.max())
    paper = results.get("misalign_0.02deg")
    s_p = float(paper.mean.max()) if paper is not None else float("nan")
    mode = paper.case.navigator.calibration if paper is not None else "?"
    rows.append(("5.2 beyond the paper: without the manoeuvre the estimator does not learn g x delta as a bias",
                 f"straight, 0.02 deg: ekf largest {s_e:.0f} m; the paper's scheme ({mode}) {s_p:.0f} m; "
                 f"uncalibrated {s_u:.0f} m", "ekf's largest mean error at most the uncalibrated one",
                 "met" if s_e <= s_u else "not met"))
    return rows


def estimator_table(results: dict[str, CaseResult]) -> list[str]:
    """Markdown lines: every estimator case's final and largest mean error and its ratio to the bound
    of its route (the filter told the true errors: only noise remains)."""
    lines = ["| case | final mean error (m) | largest mean error (m) | final / bound | largest / bound |",
             "|---|---|---|---|---|"]
    for name, r in results.items():
        if not name.startswith(EST):
            continue
        route = name.split("/")[1]
        b = results.get(f"{EST}{route}/bound/misalign_0.02deg")
        fr = r.mean[-1] / b.mean[-1] if b is not None else float("nan")
        mr = r.mean.max() / b.mean.max() if b is not None else float("nan")
        lines.append(f"| {name[len(EST):]} | {r.mean[-1]:.0f} | {r.mean.max():.0f} | {fr:.2f} | {mr:.2f} |")
    return lines


ESTIMATOR_NOTE = """The estimator (`--calibration ekf`, `hil/estimator.py`) is a Kalman filter of the gyro and
accelerometer biases, scale factors and non-orthogonalities and the cold-atom sensor's misalignment
(eq. 14's one rotation), updated from every window and re-integrating it onto the cold-atom integral
turned into the body axes with the estimated misalignment.  On a straight, level leg the
misalignment's roll and pitch are confounded with the horizontal accelerometer biases (both give
g x delta); a turn makes the gyro comparison see r x delta, a hundred times the gyro bias, and since
one rotation serves both instruments the accelerometer biases then separate.  The bound is the same
filter told each realisation's true errors: no estimator beats it but by noise.  What separates the
aligned estimator from its bound is not the misalignment: it is the navigation error accumulated
before the biases are learnt (under the density reading one window's classical gyro noise, 1e-6
rad, is a hundred times the bias's contribution b T), which a filter of the sensor errors alone cannot
take back; that needs the INS error states (attitude, velocity, position) in the filter."""


def why_they_differ(results: dict[str, CaseResult]) -> dict[str, str]:
    """For claims by their opening words, the physical reason a measured difference is expected.

    The numbers are computed from the configuration of the cases run, not from their results.
    """
    from hil.imu_model import grade, increment_sigma
    why = {}
    base = results.get("calibrated_perfect")
    if base is None:
        return why
    nav, ca = base.case.navigator, base.case.cold_atom
    g = grade(nav.imu_grade)
    window_s = ca.duty_cycle / ca.frequency_hz
    dt = 1.0 / nav.imu_rate_hz

    def window_rate_sigma(convention):
        """1-sigma of the classical gyro's mean rate over one window (rad/s): s_increment / (sqrt(N) dt)."""
        return increment_sigma(g, convention, dt)[0] / (np.sqrt(window_s / dt) * dt)
    classical, per_sample, density = (window_rate_sigma(c) for c in (nav.noise_convention, "per-sample", "density"))
    why["5.3:"] = (f"Under the `{nav.noise_convention}` reading the classical gyro's own noise over one "
                  f"{window_s:.2f} s window is {classical:.1e} rad/s ({classical / 0.2e-6:.0f} times the largest "
                  f"cold-atom noise of 0.20 urad/s), so the cold-atom noise is buried in the classical noise and "
                  f"cannot change the result. Under the per-sample reading the classical window noise is "
                  f"{per_sample:.1e} rad/s, comparable to 0.20 urad/s, and the paper's trend is expected there "
                  f"(density reading: {density:.1e} rad/s).")
    b = np.radians(0.02) * 9.80665
    omega2 = 9.80665 / 6.39e6  # Schuler frequency squared, g / R with R ~ 6390 km at 3000 m
    why["5.2: above"] = (f"A misaligned cold-atom accelerometer sees gravity tilted by delta and the calibration learns a "
                  f"false horizontal accelerometer bias g delta ({b:.1e} m/s^2 at 0.02 deg), which drives a Schuler "
                  f"oscillation of amplitude up to 2 g delta / omega_s^2 ({2 * b / omega2:.0f} m): the "
                  f"error peaks near half a Schuler period and falls again, so the final value understates the "
                  f"damage; the largest error over the flight is the fair comparison with the paper's curves.")
    why["5.4: 0.5-2 Hz"] = ("With the duty cycle fixed, the sensitive time per second and the dead-time fraction are the same "
                   "at every frequency; the running filter's information about a constant bias grows with the total "
                   "sensitive time and window re-integration removes the error of the sensitive fraction, so to first "
                   "order neither depends on frequency. This run's spread between frequencies is what remains; the "
                   "paper's gain at 4-5 Hz is not predicted by this argument and is not reproduced here.")
    return why


def report_md(results: dict[str, CaseResult], meta: dict, figures: list[str], flight) -> str:
    """The REPORT.md text: what was run, each claim beside its measurement, all cases, the convention matrix."""
    lat_mid = 0.5 * (flight.initial.lat + np.radians(flight.scenario.route.end_lat_deg))
    ts = schuler_period_s(lat_mid, flight.scenario.route.altitude_m)
    lines = [
        "# Reproduction of Wright et al. 2022 (Front. Phys. 10:994459), Sections 5.1-5.4", "",
        f"Run: `{meta['command']}`", "",
        f"- {meta['realisations']} realisations, seed {meta['seed']}, flight {meta['duration_s']:.0f} s "
        f"({meta['distance_km']:.1f} km, {meta['route']}), mechanisation `{meta['mechanisation']}`, "
        f"noise convention `{meta['noise_convention']}`, calibration `{meta['calibration']}`.",
        f"- Wall time {meta['wall_s']:.0f} s on {meta['workers']} workers, "
        f"{meta['navigation_runs']} navigation runs.", "",
        "## The paper's claims beside this run", "",
        "| claim | measured here | rule | verdict |", "|---|---|---|---|"]
    for c in claims(results):
        lines.append("| " + " | ".join(c) + " |")
    why = why_they_differ(results)
    differs = [c for c in claims(results) if c[3] == "differs"]
    if differs:
        lines += ["", "### Where this run differs from the paper, and why", ""]
        for c in differs:
            text = next((v for k, v in why.items() if c[0].startswith(k)), None)
            if text is None and meta["duration_s"] < ts:
                text = (f"This run flew {meta['duration_s']:.0f} s, less than one Schuler period ({ts:.0f} s): the "
                        "bias-driven errors the paper compares have not yet grown out of the noise.")
            lines.append(f"- **{c[0]}** {text or 'No physical argument for the difference is offered here.'}")
    est_rows = estimator_rows(results)
    if est_rows:
        lines += ["", "## Section 5.2 beyond the paper: the estimator, with its bound", "",
                  "| claim | measured here | rule | verdict |", "|---|---|---|---|"]
        lines += ["| " + " | ".join(c) + " |" for c in est_rows]
        lines += [""] + estimator_table(results) + ["", ESTIMATOR_NOTE]
    lines += ["", f"Schuler period at mid-route: {ts / 60:.1f} min (2 pi sqrt(R/g)); the paper quotes 87 min "
              "(Section 5.1), about 3 % longer than the physical value.", ""]
    lines += ["## Every case", "", "| case | final mean error (m) | max mean error (m) | std of final error (m) |",
              "|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r.mean[-1]:.1f} | {r.mean.max():.1f} | {r.errors[:, -1].std():.1f} |")
    matrix = {n: r for n, r in results.items() if n.startswith("matrix/")}
    if matrix:
        lines += ["", "## Noise convention x calibration mode (the paper's open choices)", "",
                  "Same realisations, perfect cold-atom sensor at 2 Hz and duty 0.5.", "",
                  "| noise convention | calibration | uncalibrated (m) | calibrated (m) | factor |", "|---|---|---|---|---|"]
        for n, r in matrix.items():
            parts = n.split("/")
            if parts[3] != "calibrated_perfect":
                continue
            unc = matrix.get(f"matrix/{parts[1]}/none/uncalibrated")
            u = unc.mean[-1] if unc is not None else float("nan")
            lines.append(f"| {parts[1]} | {parts[2]} | {u:.0f} | {r.mean[-1]:.0f} | {u / r.mean[-1]:.2f} |")
        lines += ["", MATRIX_NOTE]
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figures]
    lines += ["", METHOD_NOTE]
    return "\n".join(lines) + "\n"


MATRIX_NOTE = """How to read this table.  Under the *density* reading (the physically standard one:
Table 1's 2.0 urad/s/sqrt(Hz) is an angle random walk) the classical gyro's noise over one 0.25 s
window is sigma = 2.0e-6 / sqrt(0.25) = 4e-6 rad/s, eighty times the 0.05 urad/s bias, so one
window's difference says almost nothing about the bias; only the running filter's average over
thousands of windows, or the window re-integration (which removes the bias *and* the noise inside
each window but leaves the dead time untouched), helps.  Under the *per-sample* reading (the
authors' toolbox) the same window's noise is 2.0e-6 * sqrt(0.005 / 0.25) = 2.8e-7 rad/s, and a
running filter pins the bias within minutes, so calibration wins by far more than the paper's
factor of two.  The combination that gives the paper's "factor of about two" with the insensitivity
to frequency and the duty-cycle trend is the per-sample reading with window re-integration: a window
corrected to the cold-atom value carries no classical error, the dead time (1 - duty) carries all of
it, so the drift falls by about the duty cycle."""

METHOD_NOTE = """## Method

- Truth: the geodesic of the surface 3000 m above WGS-84 (Clairaut's relation) from Brighton to
  Edinburgh at 100 m/s, solved to 1e-12; the IMU increments are Gauss-Legendre integrals of the
  true body rate and specific force over each 5 ms interval, consistent with the NED navigation
  equations (gravity, Earth rate, transport rate, Coriolis).
- Classical IMU: eqs. 3-4 with Table 1, biases, scale factors and non-orthogonalities drawn once
  per realisation; white noise per the chosen convention.
- Cold-atom sensor: window integrals of the true rate and specific force over the sensitive part of
  each cycle, rotated by the realisation's misalignment delta-R (eq. 14), plus white noise on the
  window mean; null outside the dynamic range.
- Navigator: the same `hil.navigator.Navigator` that the navigator service runs on the bus;
  altitude fixed by a 10 Hz altimeter as in Section 4.3.  Calibration modes: `running` (a per-axis
  constant-bias Kalman filter whose prior is the grade's bias sigma and whose measurement noise is
  the classical noise over the window plus the cold-atom sigma: the minimum-variance running mean),
  `window` (each window re-integrated with its own bias sample), `both`.
- Every case uses the same realisations (common random numbers), so differences between cases are
  not sampling noise; the standard deviation column gives the spread across realisations."""


def write(out: Path, results, meta, flight) -> None:
    """Write results.json, the figures and REPORT.md into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results_json(results, meta), indent=1))
    figures = plots(results, flight, out)
    (out / "REPORT.md").write_text(report_md(results, meta, figures, flight))
