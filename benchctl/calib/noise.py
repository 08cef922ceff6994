"""Sensor noise from the stops: Allan deviation per channel, the noise model's coefficients and the drift test.

Every stop is a stretch of rest, where the raw output is a constant plus noise, so the stops alone show the
noise with nothing modelled (DESIGN.md section 8 ``noise``; IEEE Std 952 / 1293 noise model):

- **Allan deviation** (overlapping estimator) per channel at octave cluster times tau = m / f_s, pooled over
  all stops: the squared second differences of the integrated output of every stop are summed and divided by
  their total count, so several short stops count as one long record without ever differencing across a gap.
  (allantools computes the same estimator for one contiguous record; tests/test_noise.py checks ours against
  its ``oadev`` on one stop. It has no pooling over separate pieces, which is why the sums are done here.)
- **white density** N (per sqrt(Hz)) from first differences within the stops, var(y[i+1] - y[i]) = 2 sigma^2,
  sigma = N sqrt(f_s): insensitive to a slow drift of the mean.
- **random walk** K (per sqrt(s) of bias) by maximum likelihood from block means of each stop: a stop's B block
  means of m samples are x_j = mu + wbar_j + e_j, e_j ~ N(0, sigma^2 / m), wbar the block averages of a Wiener
  process of intensity K^2 (covariance K^2 k_jk: k_jk = (j - 1/2) m dt for j < k, (j - 1) m dt + m dt / 3 on
  the diagonal), mu unknown (the contrasts orthogonal to the mean are used). Exact for white noise plus a
  random walk.
- **bias instability** B from the Allan fit sigma^2(tau) = N^2 / tau + (0.664 B)^2 + K^2 tau / 3 (weighted
  non-negative least squares, weights from each estimate's degrees of freedom): the flicker floor. Stops of
  tens of seconds rarely resolve it; it is reported as fitted (0 when the data show none).
- **Drift test** (decides the time-varying bias model of the solvers): per triad, the likelihood ratio
  LR = 2 (l(K_hat^2) - l(0)) of one random-walk intensity shared by the triad's three channels against none.
  Under no drift LR follows 1/2 chi^2_0 + 1/2 chi^2_1 (a variance on its boundary), so the test at level
  DRIFT_TEST_ALPHA (1 %) adds the drift model when LR > 5.41. The shared intensity is the prior of the
  solvers' drift model.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import minimize_scalar, nnls
from scipy.special import chdtrc  # chi2.sf's own kernel (scipy.stats would cost ~0.5 s of import)

DRIFT_TEST_ALPHA = 0.01
FLICKER = np.sqrt(2 * np.log(2) / np.pi)  # Allan deviation floor of flicker noise: 0.664 B
MIN_STOP_SAMPLES = 32
BLOCKS = 16  # block means per stop for the random-walk likelihood
TRIADS = ("accelerometer", "gyroscope")


@dataclass
class NoiseAnalysis:
    """What the stops show. Arrays over the six channels (accelerometer x y z m/s^2, gyroscope x y z rad/s)."""

    sample_rate_hz: float
    sigma: np.ndarray  # white noise per sample
    white_density: np.ndarray  # per sqrt(Hz)
    bias_instability: np.ndarray
    random_walk: np.ndarray  # per sqrt(s), per channel (maximum likelihood)
    tau_s: np.ndarray
    allan_deviation: np.ndarray  # (n_tau, 6)
    drift: dict = field(default_factory=dict)  # per triad: intensity (shared), lr, p_value, significant
    n_stops: int = 0
    n_samples: int = 0
    kinds: tuple = ("stop",)  # the segment kinds the pieces at rest came from

    def drift_intensity(self, triad: str) -> float:
        """The triad's random-walk intensity (per sqrt(s)) when the drift test found one, else 0."""
        d = self.drift.get(triad, {})
        return float(d["intensity"]) if d.get("significant") else 0.0

    def calibrated(self, S_f: np.ndarray, S_w: np.ndarray) -> "NoiseAnalysis":
        """The same analysis in calibrated units (m/s^2, rad/s) of raw data in any unit (counts): each std-like
        figure of channel i through the scale matrices, sqrt(sum_j S_ij^2 x_j^2) (the channels' noises
        independent); the drift test's statistics are unit-free, its intensity scales with the triad's RMS gain."""
        S2 = np.zeros((6, 6))
        S2[:3, :3], S2[3:, 3:] = np.asarray(S_f, float) ** 2, np.asarray(S_w, float) ** 2

        def through(x):
            return np.sqrt(np.asarray(x, float) ** 2 @ S2.T)

        drift = {}
        for i, triad in enumerate(TRIADS):
            d = dict(self.drift.get(triad, {}))
            if "intensity" in d:
                d["intensity"] = float(d["intensity"]) * float(np.sqrt(S2[3 * i:3 * i + 3].sum() / 3.0))
            drift[triad] = d
        return replace(self, sigma=through(self.sigma), white_density=through(self.white_density),
                       bias_instability=through(self.bias_instability), random_walk=through(self.random_walk),
                       allan_deviation=through(self.allan_deviation), drift=drift)

    def to_dict(self) -> dict:
        """The result file's ``noise`` section (DESIGN.md section 8), with the Allan table and the drift test."""
        out = {}
        for i, triad in enumerate(TRIADS):
            c = slice(3 * i, 3 * i + 3)
            out[triad] = {"white_density": self.white_density[c].tolist(),
                          "bias_instability": self.bias_instability[c].tolist(),
                          "random_walk": self.random_walk[c].tolist(),
                          "allan_deviation": self.allan_deviation[:, c].tolist(),
                          "drift_test": {k: _plain(v) for k, v in self.drift.get(triad, {}).items()}}
        out["tau_s"] = self.tau_s.tolist()
        what = "stops" if self.kinds == ("stop",) else "static intervals (" + ", ".join(self.kinds) + ")"
        out["source"] = f"{self.n_stops} {what}, {self.n_samples} samples at {self.sample_rate_hz:g} Hz"
        return out


# ----------------------------------------------------------------------------------------------- Allan
def allan_sums(y: np.ndarray, m: int):
    """Sum of squared overlapping second differences of the integrated record and their count, for cluster
    size m (samples), per channel: the overlapping Allan variance is sum / (2 m^2 count) in the record's units."""
    n = len(y)
    if n < 2 * m + 1:
        return np.zeros(y.shape[1]), 0
    x = np.vstack([np.zeros((1, y.shape[1])), np.cumsum(y, axis=0)])
    d = x[2 * m:] - 2 * x[m:-m] + x[:-2 * m]
    return (d**2).sum(axis=0), len(d)


def pooled_allan_deviation(pieces: list[np.ndarray], fs: float, ms: np.ndarray):
    """Overlapping Allan deviation (n_tau, channels) at cluster sizes ``ms`` pooled over separate pieces, and
    the number of terms behind each tau."""
    adev = np.full((len(ms), pieces[0].shape[1]), np.nan)
    counts = np.zeros(len(ms), int)
    for i, m in enumerate(ms):
        total, count = 0.0, 0
        for y in pieces:
            s, c = allan_sums(y, int(m))
            total, count = total + s, count + c
        if count:
            adev[i] = np.sqrt(total / (2.0 * m * m * count))
            counts[i] = count
    return adev, counts


def _fit_noise_model(tau, avar, edf):
    """Non-negative (N^2, C, K^2) of sigma^2(tau) = N^2 / tau + C + K^2 tau / 3, rows weighted by the estimate's
    relative standard error sqrt(2 / edf)."""
    A = np.column_stack([1.0 / tau, np.ones_like(tau), tau / 3.0])
    w = 1.0 / (avar * np.sqrt(2.0 / edf))
    coef, _ = nnls(A * w[:, None], avar * w)
    return coef


# ----------------------------------------------------------------------------------------------- random walk
def _wiener_block_cov(n_blocks: int, m: int, dt: float) -> np.ndarray:
    """k_jk of the module docstring: covariance of block means of a unit Wiener process (s)."""
    j = np.arange(n_blocks)
    T = m * dt
    mid = (j + 0.5) * T
    K = np.minimum.outer(mid, mid)
    K[j, j] = j * T + T / 3.0
    return K


def _contrasts(n: int, also: np.ndarray | None = None) -> np.ndarray:
    """Orthonormal rows orthogonal to the constant vector (and to ``also``, e.g. the block temperatures)."""
    fixed = [np.ones(n)] + ([also - also.mean()] if also is not None and np.ptp(also) > 0 else [])
    q, _ = np.linalg.qr(np.column_stack(fixed + [np.eye(n)[:, i] for i in range(n - len(fixed))]))
    return q[:, len(fixed):].T


@dataclass
class _StopBlocks:
    z: np.ndarray  # (n_blocks - 1, channels) contrasts rotated onto the eigenvectors
    lam: np.ndarray  # eigenvalues of H K H^T (s)
    m: int


def _stop_blocks(y: np.ndarray, dt: float, temp: np.ndarray | None = None) -> _StopBlocks | None:
    n = len(y)
    nb = min(BLOCKS, n // 8)
    if nb < 4:
        return None
    m = n // nb
    x = y[:nb * m].reshape(nb, m, -1).mean(axis=1)
    H = _contrasts(nb, None if temp is None else temp[:nb * m].reshape(nb, m).mean(axis=1))
    lam, V = np.linalg.eigh(H @ _wiener_block_cov(nb, m, dt) @ H.T)
    return _StopBlocks(z=V.T @ (H @ x), lam=lam, m=m)


def _loglik(q2: float, blocks: list[_StopBlocks], sigma: np.ndarray) -> float:
    """Gaussian log-likelihood (constants dropped) of the block contrasts of every stop, channels ``sigma``."""
    total = 0.0
    for b in blocks:
        var = (sigma**2 / b.m)[None, :] + q2 * b.lam[:, None]
        total -= 0.5 * float(np.sum(np.log(var) + b.z**2 / var))
    return total


def random_walk_mle(blocks: list[_StopBlocks], sigma: np.ndarray):
    """(K^2 hat, LR against K = 0) for the channels in ``sigma`` sharing one intensity."""
    if not blocks:
        return 0.0, 0.0
    l0 = _loglik(0.0, blocks, sigma)
    # the search runs over log K^2 from far below any detectable walk up to a wander of 100 sigma per second
    lo, hi = np.log(1e-8 * float(np.min(sigma)) ** 2), np.log(1e4 * float(np.max(sigma)) ** 2)
    res = minimize_scalar(lambda u: -_loglik(np.exp(u), blocks, sigma), bounds=(lo, hi), method="bounded",
                          options={"xatol": 1e-4})
    q2, l1 = float(np.exp(res.x)), -float(res.fun)
    if l1 <= l0:
        return 0.0, 0.0
    return q2, 2.0 * (l1 - l0)


def drift_p_value(lr: float) -> float:
    """P(LR > lr) under no drift: 1/2 chi^2_0 + 1/2 chi^2_1 (module docstring)."""
    return 1.0 if lr <= 0 else 0.5 * float(chdtrc(1, lr))


def white_sigma(pieces: list[np.ndarray]) -> np.ndarray:
    """White noise per sample per channel from first differences within each piece at rest (module docstring:
    var(y[i+1] - y[i]) = 2 sigma^2, insensitive to a slow drift of the mean)."""
    d1 = np.vstack([np.diff(y, axis=0) for y in pieces])
    return np.maximum(np.sqrt(np.mean(d1**2, axis=0) / 2.0), 1e-12)


# ----------------------------------------------------------------------------------------------- entry point
def recording_temperature(recording) -> np.ndarray | None:
    extra = getattr(recording, "extra", None) or {}
    temp = extra.get("temp") if isinstance(extra, dict) else None
    if temp is None:
        temp = getattr(recording, "temperature", None)
    if temp is None:
        return None
    temp = np.asarray(temp, float)
    return temp if temp.shape == np.shape(recording.t) and np.all(np.isfinite(temp)) else None


def stop_pieces(recording, mask=None, with_temperature: bool = False, kinds=("stop",)):
    """Raw samples (n, 6) of each stop of a recording (accelerometer, then gyro), clipped samples removed
    when ``mask`` (per sample, True = usable) is given; with_temperature: also each stop's temperatures.
    ``kinds``: the segment kinds at rest to take (("stop", "pose") for the multi-position solver)."""
    temp = recording_temperature(recording) if with_temperature else None
    pieces, temps = [], []
    t = np.asarray(recording.t, float)
    for seg in recording.segments:
        kind = seg.get("kind") if isinstance(seg, dict) else seg.kind
        if kind not in kinds:
            continue
        if hasattr(recording, "segment_samples"):
            sl = recording.segment_samples(seg)
        else:  # a simulator's run: segments as mappings
            sl = slice(int(np.searchsorted(t, seg["start"] - 1e-9, "left")),
                       int(np.searchsorted(t, seg["end"] + 1e-9, "right")))
        keep = np.ones(sl.stop - sl.start, bool) if mask is None else mask[sl]
        y = np.hstack([recording.accel[sl], recording.gyro[sl]])[keep]
        if len(y) >= MIN_STOP_SAMPLES:
            pieces.append(y)
            temps.append(None if temp is None else temp[sl][keep])
    return (pieces, temps) if with_temperature else pieces


def analyse_noise(recording, mask=None, temperature_span_k: float = 2.0, kinds=("stop",)) -> NoiseAnalysis | None:
    """The noise analysis of a recording's stops (module docstring); None when it has no stop long enough.
    When the recording's temperature spans ``temperature_span_k`` or more (the solvers then model the biases'
    temperature coefficients), the random-walk likelihood uses only block contrasts orthogonal to each stop's
    temperature, so that a warming IMU is not taken for a drifting one. ``kinds``: as :func:`stop_pieces` (the
    multi-position solver's recordings rest in poses)."""
    pieces, temps = stop_pieces(recording, mask, with_temperature=True, kinds=kinds)
    if not pieces:
        return None
    all_t = [x for x in temps if x is not None]
    warming = len(all_t) == len(temps) and np.ptp(np.concatenate(all_t)) >= temperature_span_k
    fs = float(getattr(recording, "sample_rate_hz", 0.0) or 1.0 / np.median(np.diff(recording.t)))
    dt = 1.0 / fs
    sigma = white_sigma(pieces)
    longest = max(len(y) for y in pieces)
    ms = 2 ** np.arange(0, max(1, int(np.log2(max(longest // 3, 1))) + 1))
    adev, counts = pooled_allan_deviation(pieces, fs, ms)
    ok = counts > 0
    tau = ms[ok] / fs
    adev, counts, ms = adev[ok], counts[ok], ms[ok]
    blocks = [b for y, T in zip(pieces, temps) if (b := _stop_blocks(y, dt, T if warming else None)) is not None]
    white = sigma / np.sqrt(fs)
    instability = np.zeros(6)
    for c in range(6):
        edf = np.maximum(counts / ms, 1.0)
        coef = _fit_noise_model(tau, adev[:, c] ** 2, edf)
        instability[c] = np.sqrt(coef[1]) / FLICKER
    rw = np.zeros(6)
    for c in range(6):
        q2, _ = random_walk_mle([_StopBlocks(b.z[:, [c]], b.lam, b.m) for b in blocks], sigma[[c]])
        rw[c] = np.sqrt(q2)
    drift = {}
    for i, triad in enumerate(TRIADS):
        c = slice(3 * i, 3 * i + 3)
        q2, lr = random_walk_mle([_StopBlocks(b.z[:, c], b.lam, b.m) for b in blocks], sigma[c])
        p = drift_p_value(lr)
        drift[triad] = {"intensity": float(np.sqrt(q2)), "lr": float(lr), "p_value": p,
                        "significant": bool(p < DRIFT_TEST_ALPHA),
                        "test": f"likelihood ratio, 1/2 chi2_0 + 1/2 chi2_1, level {DRIFT_TEST_ALPHA:g}"}
    return NoiseAnalysis(sample_rate_hz=fs, sigma=sigma, white_density=white, bias_instability=instability,
                         random_walk=rw, tau_s=tau, allan_deviation=adev, drift=drift, n_stops=len(pieces),
                         n_samples=int(sum(len(y) for y in pieces)), kinds=tuple(kinds))


def noise_summary(noise: dict) -> list[str]:
    """Console lines for a result's ``noise`` section (units a technician reads beside SI)."""
    lines = [f"noise at rest ({noise.get('source', '')}):"]
    for triad, (u_white, k_white, u_rw, k_rw) in (
            ("accelerometer", ("ug/sqrt(Hz)", 1e6 / 9.80665, "m/s^2/sqrt(s)", 1.0)),
            ("gyroscope", ("deg/sqrt(h)", np.degrees(1) * 60, "deg/h/sqrt(s)", np.degrees(1) * 3600))):
        d = noise.get(triad)
        if not d:
            continue
        white = ", ".join(f"{v * k_white:.3g}" for v in d["white_density"])
        bi = ", ".join(f"{v:.2e}" for v in d["bias_instability"])
        rw = ", ".join(f"{v * k_rw:.3g}" for v in d["random_walk"])
        test = d.get("drift_test") or {}
        drift = (f"; drift test LR {test['lr']:.3g}, p {test['p_value']:.2g}: "
                 + ("drift modelled" if test.get("significant") else "no drift")) if test else ""
        lines.append(f"  {triad}: white {white} {u_white}; bias instability {bi} SI; random walk {rw} "
                     f"{u_rw}{drift}")
    return lines


def _plain(v):
    if isinstance(v, np.generic):
        return v.item()
    return v
