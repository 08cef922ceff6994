"""The figures of report.html, drawn with matplotlib (the ``report`` extra) as inline SVG.

Each function returns a :class:`Figure` (title, SVG text, caption) or None when the run has nothing to show;
every figure has labelled axes with units and a caption that says what to look for. :func:`available` is
False without matplotlib; the report then says so instead of drawing.
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass

import numpy as np

from benchctl.calib.model import G0

DEG_H = np.degrees(1.0) * 3600.0  # (deg/h) per (rad/s)
AXIS_COLOURS = ("#d62728", "#1a9c3a", "#1f5fd6")  # x, y, z
MAX_POINTS = 1500  # per line: keeps the page light (a few hundred kB) and the shape intact


@dataclass
class Figure:
    title: str
    svg: str
    caption: str


def available() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # no display on a bench PC or in CI
    import matplotlib.pyplot as plt

    plt.rcParams.update({"svg.fonttype": "none", "font.size": 9, "axes.grid": True, "grid.alpha": 0.3,
                         "figure.dpi": 100, "axes.titlesize": 10})
    return plt


def _fixed_layout(fig) -> None:
    """Margins and gaps in inches (room for the tick labels, axis labels and titles at the page's 9 pt font),
    instead of ``tight_layout``, which lays every tick label out once more before the drawing does: it was
    ~40 % of the page's drawing time (benchmarks/README_report.md)."""
    w, h = fig.get_size_inches()
    axes = [ax for ax in fig.axes if ax.get_visible()]
    if not axes:
        return
    spec = axes[0].get_subplotspec()
    rows, cols = spec.get_gridspec().get_geometry() if spec is not None else (1, 1)
    left, right, bottom, top, gap_w, gap_h = 0.9, 0.15, 0.5, 0.35, 0.95, 0.6
    ax_w = (w - left - right - gap_w * (cols - 1)) / cols
    ax_h = (h - bottom - top - gap_h * (rows - 1)) / rows
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h,
                        wspace=gap_w / ax_w, hspace=gap_h / ax_h)


def _svg(fig) -> str:
    buf = io.StringIO()
    _fixed_layout(fig)
    fig.savefig(buf, format="svg")
    import matplotlib.pyplot as plt

    plt.close(fig)
    text = buf.getvalue()
    text = re.sub(r"<metadata>.*?</metadata>", "", text[text.index("<svg"):], flags=re.S)
    # ids must stay unique when several figures share the page
    prefix = f"f{abs(hash(text)) % 10**8}"
    text = re.sub(r'id="([^"]+)"', lambda m: f'id="{prefix}{m.group(1)}"', text)
    return re.sub(r'(href="#|url\(#)([^")]+)', lambda m: f"{m.group(1)}{prefix}{m.group(2)}", text)


def _decimate(n: int, max_points: int = MAX_POINTS) -> slice:
    return slice(None, None, max(1, n // max_points))


def _calibrated(cal, recording, sl=slice(None)):
    f = recording.accel[sl] @ cal.S_f.T + cal.b_f
    w = recording.gyro[sl] @ cal.S_w.T + cal.b_w
    return f, w


# ============================================================================================== record
def record_figures(recording) -> list[Figure]:
    """Per mounting: raw specific force and rate per axis over time, the steady segments shaded."""
    plt = _pyplot()
    out = []
    for m in recording.mountings:
        sl = recording.mounting_samples(m)
        t = recording.t[sl]
        if len(t) < 2:
            continue
        d = _decimate(len(t))
        fig, (ax_f, ax_w) = plt.subplots(2, 1, figsize=(9.5, 4.6), sharex=True)
        for ax in (ax_f, ax_w):
            for seg in (s for s in recording.segments if s.mounting == m):
                ax.axvspan(seg.start, seg.end, color="#dde8ff" if seg.kind == "spin" else "#e6e6e6", zorder=0)
        for seg in (s for s in recording.segments if s.mounting == m):
            label = seg.kind + (f" {seg.rate:g} rad/s" if seg.rate is not None else "")
            ax_f.text(0.5 * (seg.start + seg.end), 1.02, label, transform=ax_f.get_xaxis_transform(),
                      ha="center", va="bottom", fontsize=8)
        for i, name in enumerate("xyz"):
            ax_f.plot(t[d], recording.accel[sl][d, i], color=AXIS_COLOURS[i], lw=0.8, label=f"f'{name}")
            ax_w.plot(t[d], recording.gyro[sl][d, i], color=AXIS_COLOURS[i], lw=0.8, label=f"ω'{name}")
        ax_f.set_ylabel("specific force f' (m/s²)")
        ax_w.set_ylabel("rate ω' (rad/s)")
        ax_w.set_xlabel("time (s, IMU clock)")
        ax_f.legend(loc="upper right", ncol=3, fontsize=8)
        ax_w.legend(loc="upper right", ncol=3, fontsize=8)
        out.append(Figure(f"Record, mounting {m}", _svg(fig),
                          f"Mounting {m}: the raw accelerometer (top) and gyro (bottom) samples per axis; the "
                          "segments the solvers use are shaded (grey: stop, blue: spin) and named above. A spin "
                          "shows gravity turning through the two axes across the shaft; the axis along it stays "
                          "flat."))
    return out


# ============================================================================================== residuals
def segment_residuals(cal, recording) -> list[dict]:
    """Per segment: time, |f| - g (m/s^2) and the rate along the shaft less the commanded rate (rad/s), with
    the calibration applied. Both are gauge-free and zero-mean white noise for a right calibration (the
    Earth rate, < 7.3e-5 rad/s, and a lever arm's centripetal term are left in)."""
    g = float(recording.site.gravity)
    out = []
    for m in recording.mountings:
        segs = [s for s in recording.segments if s.mounting == m]
        spins = [s for s in segs if s.kind == "spin" and s.rate]
        shaft = None
        if spins:  # the shaft direction in the calibrated frame: the mean rate of the mounting's spins
            _, w_spin = _calibrated(cal, recording, recording.segment_samples(spins[0]))
            shaft = w_spin.mean(axis=0) * np.sign(spins[0].rate)
            shaft /= np.linalg.norm(shaft)
        for seg in segs:
            if seg.kind not in ("stop", "spin"):
                continue
            sl = recording.segment_samples(seg)
            f, w = _calibrated(cal, recording, sl)
            r_f = np.linalg.norm(f, axis=1) - g
            r_w = None if shaft is None else w @ shaft - (seg.rate or 0.0)
            out.append({"segment": seg, "t": recording.t[sl], "accel": r_f, "gyro": r_w})
    return out


def residual_figures(cal, recording, noise: tuple[float, float] | None) -> list[Figure]:
    plt = _pyplot()
    res = segment_residuals(cal, recording)
    if not res:
        return []
    fig, axes = plt.subplots(2, 1, figsize=(9.5, 4.6), sharex=True)
    for k, (key, unit, scale, label) in enumerate((("accel", "mm/s²", 1e3, "|f| − g"),
                                                   ("gyro", "mrad/s", 1e3, "ω·s − rate"))):
        ax = axes[k]
        for r in res:
            if r[key] is None:
                continue
            seg = r["segment"]
            colour = "#1f5fd6" if seg.kind == "spin" else "#555555"
            d = _decimate(len(r["t"]), 300)
            ax.plot(r["t"][d], scale * r[key][d], ".", ms=1.5, color=colour, alpha=0.35, rasterized=True)
            n = max(1, int(round(1.0 / np.median(np.diff(r["t"])))))  # 1 s means
            m = len(r[key]) // n
            if m:
                ax.plot(r["t"][:m * n].reshape(m, n).mean(1), scale * r[key][:m * n].reshape(m, n).mean(1),
                        "-", lw=1.6, color=colour)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_ylabel(f"{label} ({unit})")
    axes[1].set_xlabel("time (s, IMU clock)")
    axes[0].set_title("residuals per segment (dots: samples; lines: 1 s means; grey stops, blue spins)")
    figs = [Figure("Residuals over time", _svg(fig),
                   "Residuals of every stop and spin with the result applied: the specific force's magnitude less "
                   "gravity (top) and the rate along the shaft less the commanded rate (bottom). A right "
                   "calibration leaves white noise about zero; a slope or a step between segments is a model "
                   "error (a wrong scale factor shows as an offset in the spins).")]
    fig, axes = plt.subplots(1, 2, figsize=(9.5, 3.2))
    for k, (key, unit, scale, label) in enumerate((("accel", "mm/s²", 1e3, "|f| − g"),
                                                   ("gyro", "mrad/s", 1e3, "ω·s − rate"))):
        ax = axes[k]
        values = np.concatenate([r[key] for r in res if r[key] is not None]) if any(
            r[key] is not None for r in res) else np.array([])
        if values.size == 0:
            ax.set_visible(False)
            continue
        x = scale * values
        ax.hist(x, bins=60, density=True, color="#9bb7e0", edgecolor="#4a6fa5", label="residuals")
        sigma = None if noise is None else scale * noise[k]
        text = f"RMS {np.sqrt(np.mean(x ** 2)):.3g} {unit}"
        if sigma:
            grid = np.linspace(x.min(), x.max(), 200)
            ax.plot(grid, np.exp(-0.5 * (grid / sigma) ** 2) / (sigma * np.sqrt(2 * np.pi)), "k-", lw=1.5,
                    label=f"noise N(0, {sigma:.3g})")
            text += f" = {np.sqrt(np.mean(x ** 2)) / sigma:.2f} σ"
        ax.set_xlabel(f"{label} ({unit})")
        ax.set_ylabel(f"density (1/({unit}))")
        ax.set_title(text)
        ax.legend(fontsize=8)
    figs.append(Figure("Residuals against the noise", _svg(fig),
                       "Histograms of the residuals above (every sample of every segment) with the white noise the "
                       "stops show per sample (the solver's own noise estimate) drawn over them. RMS near 1 σ and "
                       "the same shape: the residuals are the sensor's noise. A wider or skewed histogram: "
                       "something the model lacks."))
    return figs


# ============================================================================================== spectra
def spectrum_figures(recording) -> list[Figure]:
    """Each spin's accelerometer amplitude spectrum with the FFT method's fitted rate and harmonic amplitudes."""
    from benchctl.calib.fft import extract_features

    plt = _pyplot()
    try:
        feats = extract_features(recording)
    except Exception:  # noqa: BLE001 - a recording the FFT method refuses has no fitted harmonics to show
        return []
    if not feats.spins:
        return []
    n = len(feats.spins)
    cols = min(3, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(9.5, 2.8 * rows), squeeze=False)
    segments = list(recording.segments)
    for k, spin in enumerate(feats.spins):
        ax = axes[k // cols][k % cols]
        seg = segments[spin.index]
        sl = recording.segment_samples(seg)
        t, f = recording.t[sl], recording.accel[sl]
        dt = float(np.median(np.diff(t)))
        window = np.hanning(len(t))
        nfft = 4 * len(t)
        freq = np.fft.rfftfreq(nfft, dt)
        f_spin = spin.rate / (2 * np.pi)
        band = freq <= 3.5 * f_spin
        for i, name in enumerate("xyz"):
            # amplitude spectrum: a tone of amplitude a shows as a peak of height a
            amp = 2 * np.abs(np.fft.rfft((f[:, i] - f[:, i].mean()) * window, nfft)) / window.sum()
            ax.semilogy(freq[band], np.maximum(amp[band], 1e-9), color=AXIS_COLOURS[i], lw=0.9, label=f"f'{name}")
            fitted = float(np.hypot(spin.R[i], spin.I[i]))
            ax.plot([f_spin], [max(fitted, 1e-9)], "o", mfc="none", mec=AXIS_COLOURS[i], ms=8, mew=1.5)
        for h in (1, 2, 3):
            ax.axvline(h * f_spin, color="k", lw=0.6, ls=":" if h > 1 else "--")
        ax.set_title(f"mounting {spin.mounting} spin: {spin.rate:.5f} rad/s fitted", fontsize=9)
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylabel("amplitude (m/s²)")
        ax.set_ylim(1e-6, 30)
        if k == 0:
            ax.legend(fontsize=7, loc="upper right")
    for k in range(n, rows * cols):
        axes[k // cols][k % cols].set_visible(False)
    return [Figure("Spin spectra", _svg(fig),
                   "Amplitude spectrum of each spin's accelerometer samples per axis (Hann window). The dashed line "
                   "is the spin rate the FFT method fitted, the dotted ones its 2nd and 3rd harmonics; the "
                   "circles are the fitted first-harmonic amplitudes, which should sit on the peaks. The axis "
                   "along the shaft shows no peak; a 2nd harmonic above the noise floor is a rate non-uniformity "
                   "or a lever arm.")]


# ============================================================================================== EKF
def ekf_history_figure(history) -> Figure | None:
    """The EKF's estimates after every block with +-1 sigma bands: scale factors and biases of both triads,
    one panel per axis, each zoomed on the converged value (the prior's width at the start would hide it)."""
    if history is None or history.theta is None or len(history.t) == 0:
        return None
    plt = _pyplot()
    names = history.names()
    d = _decimate(len(history.t), 300)
    t = history.t[d]
    quantities = (("accel scale error (ppm)", [names.index(f"S_f[{i}{i}]") for i in range(3)], 1e6, -1.0),
                  ("accel bias (mg)", [names.index(f"b_f[{a}]") for a in "xyz"], 1e3 / G0, 0.0),
                  ("gyro scale error (ppm)", [names.index(f"S_w[{i}{i}]") for i in range(3)], 1e6, -1.0),
                  ("gyro bias (deg/h)", [names.index(f"b_w[{a}]") for a in "xyz"], DEG_H, 0.0))
    fig, axes = plt.subplots(4, 3, figsize=(9.5, 8.6), sharex=True)
    restarts = [history.t[np.argmax(history.mounting == m)] for m in np.unique(history.mounting)[1:]]
    for row, (label, idx, scale, offset) in zip(axes, quantities):
        for i, (ax, j) in enumerate(zip(row, idx)):
            value = scale * (history.theta[d, j] + offset)
            sigma = scale * history.sigma[d, j]
            ax.fill_between(t, value - sigma, value + sigma, color=AXIS_COLOURS[i], alpha=0.25, lw=0)
            ax.plot(t, value, color=AXIS_COLOURS[i], lw=1.0)
            final, final_sigma = value[-1], sigma[-1]
            ax.set_ylim(final - 25 * final_sigma, final + 25 * final_sigma)
            for r in restarts:
                ax.axvline(r, color="k", lw=0.6, ls="--")
            ax.set_title(f"{'xyz'[i]}: {final:.4g} ± {final_sigma:.2g}", fontsize=8)
            if i == 0:
                ax.set_ylabel(label, fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("time (s, IMU clock)")
    return Figure("EKF estimates over time", _svg(fig),
                  "The generalized Kalman filter's estimate of each scale error and bias after every block of its "
                  "final (linearised) pass, with its ±1 σ band (one panel per axis, zoomed on ±25 final σ; panel "
                  "titles give the result); dashed lines are the mounting restarts. A band narrows when a mounting "
                  "makes its parameter observable (the spins for the axes across the shaft) and the estimate "
                  "settles inside it: an estimate that keeps drifting outside its band is an inconsistent filter.")


# ============================================================================================== Allan deviation
def allan_figure(recording, noise: tuple[float, float] | None) -> Figure | None:
    """Overlapping Allan deviation of the stops per channel, pooled over the stops (the estimator of
    ``calib.noise``, the one the result's noise section comes from)."""
    from .calib.noise import pooled_allan_deviation

    plt = _pyplot()
    stops = [s for s in recording.segments if s.kind == "stop"]
    if not stops:
        return None
    rate = float(getattr(recording, "sample_rate_hz", 0.0) or 1.0 / np.median(np.diff(recording.t)))
    shortest = min(recording.segment_samples(s).stop - recording.segment_samples(s).start for s in stops)
    ms = np.unique(np.round(np.logspace(0, np.log10(max(2, shortest // 3)), 10)).astype(int))
    taus = ms / rate
    fig, axes = plt.subplots(1, 2, figsize=(9.5, 3.4))
    for k, (data, unit, label) in enumerate(((recording.accel, "m/s²", "accelerometer"),
                                            (recording.gyro, "rad/s", "gyro"))):
        ax = axes[k]
        pieces = [data[recording.segment_samples(s)] for s in stops]
        pieces = [p - p.mean(axis=0) for p in pieces if len(p)]
        adev, counts = pooled_allan_deviation(pieces, rate, ms)
        ok = counts > 0
        for i, name in enumerate("xyz"):
            ax.loglog(taus[ok], adev[ok, i], "o-", ms=3, color=AXIS_COLOURS[i], label=f"{name}")
        if noise is not None:
            ax.loglog(taus, noise[k] / np.sqrt(taus * rate), "k--", lw=1,
                      label=f"white noise {noise[k]:.2g} {unit}/sample")
        ax.set_xlabel("averaging time τ (s)")
        ax.set_ylabel(f"Allan deviation ({unit})")
        ax.set_title(f"{label}, pooled over {len(stops)} stops")
        ax.legend(fontsize=7)
    return Figure("Allan deviation of the stops", _svg(fig),
                  "Overlapping Allan deviation of every stop's samples per channel, pooled over the stops "
                  "(the estimator of the result's noise section). White noise falls as τ^-1/2 along the dashed "
                  "line of the noise the solver assumed; a flattening is bias instability, a rise a random walk "
                  "or drift, both beyond the white-noise model the uncertainties rest on. The longest τ is a "
                  "third of the shortest stop.")


# ============================================================================================== limits
def limits_figure(cal, limits) -> Figure | None:
    """Every scale error, misalignment and bias (±1 sigma) against its acceptance limit and marginal band."""
    if limits is None:
        return None
    plt = _pyplot()
    rows = []
    for triad, S, b, Sd, bd, lim, bias_unit, bias_scale in (
            ("accelerometer", cal.S_f, cal.b_f, cal.S_f_std, cal.b_f_std, limits.accelerometer, "mg", 1e3 / G0),
            ("gyroscope", cal.S_w, cal.b_w, cal.S_w_std, cal.b_w_std, limits.gyroscope, "deg/h", DEG_H)):
        off = ~np.eye(3, dtype=bool)
        pairs = [(i, j) for i in range(3) for j in range(3) if i != j]
        rows.append((f"{triad} scale error", "ppm", 1e6, [f"{a}" for a in "xyz"], np.diag(S) - 1,
                     None if Sd is None else np.diag(Sd), lim.scale_error))
        rows.append((f"{triad} misalignment", "mrad", 1e3, [f"{'xyz'[i]}{'xyz'[j]}" for i, j in pairs], S[off],
                     None if Sd is None else Sd[off], lim.misalignment))
        rows.append((f"{triad} bias", bias_unit, bias_scale, list("xyz"), b, bd, lim.bias))
    fig, axes = plt.subplots(2, 3, figsize=(9.5, 5.0))
    for ax, (label, unit, scale, names, values, sigmas, limit) in zip(axes.ravel(), rows):
        x = np.arange(len(values))
        v = scale * np.asarray(values)
        e = None if sigmas is None else scale * np.asarray(sigmas)
        if limit is not None:
            L = scale * limit
            ax.axhspan(-L, L, color="#e3f4e3", zorder=0)
            for sgn in (-1, 1):
                ax.axhline(sgn * L, color="#c00000", lw=1.2)
                ax.axhline(sgn * limits.marginal * L, color="#d08000", lw=1, ls="--")
            colours = ["#c00000" if abs(a) > L else "#d08000" if abs(a) > limits.marginal * L else "#0b7a2a"
                       for a in v]
            ax.set_ylim(-1.25 * max(L, np.max(np.abs(v))), 1.25 * max(L, np.max(np.abs(v))))
        else:
            colours = ["#333333"] * len(v)
            ax.text(0.5, 0.92, "no limit", transform=ax.transAxes, ha="center", fontsize=8)
        ax.errorbar(x, v, yerr=e, fmt="none", ecolor="#333", capsize=3, lw=1)
        ax.scatter(x, v, c=colours, s=28, zorder=3)
        ax.set_xticks(x, names)
        ax.set_ylabel(unit)
        ax.set_title(label, fontsize=9)
    return Figure("Parameters against their limits", _svg(fig),
                  "Every scale error, misalignment and bias of both triads (dots, ±1 σ bars) against the "
                  "procedure's acceptance limit (red lines; the green band passes) and the marginal threshold "
                  "(orange dashed). A dot beyond the orange line is MARGINAL, beyond the red one FAIL.")


# ============================================================================================== history
def history_figure(cal, earlier: list, serial: str) -> Figure | None:
    """The DUT's earlier calibrations (results database) and this one: scale errors and biases with ±1 sigma."""
    if not earlier:
        return None
    plt = _pyplot()
    cals = [r.calibration for r in earlier] + [cal]
    labels = [str(r.stored_at)[:16].replace("T", " ") for r in earlier] + ["this run"]
    panels = (("accelerometer scale error (ppm)", lambda c: (np.diag(c.S_f) - 1) * 1e6,
               lambda c: None if c.S_f_std is None else np.diag(c.S_f_std) * 1e6),
              ("accelerometer bias (mg)", lambda c: c.b_f * 1e3 / G0,
               lambda c: None if c.b_f_std is None else c.b_f_std * 1e3 / G0),
              ("gyro scale error (ppm)", lambda c: (np.diag(c.S_w) - 1) * 1e6,
               lambda c: None if c.S_w_std is None else np.diag(c.S_w_std) * 1e6),
              ("gyro bias (deg/h)", lambda c: c.b_w * DEG_H, lambda c: None if c.b_w_std is None else c.b_w_std * DEG_H))
    x = np.arange(len(cals))
    fig, axes = plt.subplots(2, 2, figsize=(9.5, 5.2), sharex=True)
    for ax, (label, value_of, sigma_of) in zip(axes.ravel(), panels):
        values = np.array([value_of(c) for c in cals])
        for i in range(3):
            sig = [sigma_of(c) for c in cals]
            err = None if any(s is None for s in sig) else np.array([s[i] for s in sig])
            ax.errorbar(x + (i - 1) * 0.08, values[:, i], yerr=err, fmt="o-", ms=4, lw=1, capsize=2,
                        color=AXIS_COLOURS[i], label="xyz"[i])
        ax.set_ylabel(label)
        ax.legend(fontsize=7, ncol=3)
    for ax in axes[1]:
        ax.set_xticks(x, labels, rotation=30, ha="right", fontsize=7)
        ax.set_xlabel("stored (UTC)")
    return Figure("Earlier calibrations of this DUT", _svg(fig),
                  f"The results database's earlier calibrations of DUT {serial} and this run's (right), with ±1 σ "
                  "bars. A unit's parameters should repeat within their bars; a trend is ageing or a fixture "
                  "problem, a jump a change to the unit or the bench.")
