"""The wind fit and the layer detection on frozen flow from a generator apart from the plant.

Nothing of ``hil_sim`` is used: von Karman screens by FFT on a 1024^2 grid, each layer moved by
v t with bilinear interpolation (the plant uses other screens and shifts), slopes as the mean
finite-difference OPD gradient over each of 9 x 9 subapertures of an 8.2 m pupil (obstruction
1.1 m), Gaussian slope noise of 20 nrad, 500 Hz. Prints, per case, the estimated wind, its
quality, the layer verdict and the layers found, against the truth in the case's name.

Run::

    python benchmarks/independent_frozen_flow.py
"""

import json

import numpy as np

from prex_ctrl.estimation.layers import detect_layers
from prex_ctrl.estimation.wind_fit import estimate_wind



def screen(n: int, dx: float, r0: float, L0: float, rng: np.random.Generator) -> np.ndarray:
    """Periodic von Karman OPD screen, m: n x n samples of dx m, r0 (500 nm) and L0 in m."""
    fx = np.fft.fftfreq(n, dx)
    f2 = fx[None, :] ** 2 + fx[:, None] ** 2 + 1.0 / L0 ** 2
    psd = 0.023 * r0 ** (-5 / 3) * f2 ** (-11 / 6)
    psd[0, 0] = 0
    c = (rng.normal(size=(n, n)) + 1j * rng.normal(size=(n, n))) * np.sqrt(psd) / (n * dx)
    return np.real(np.fft.ifft2(c)) * n * n * 500e-9 / (2 * np.pi)  # OPD, m at 500 nm



def bilinear(s: np.ndarray, y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Screen ``s`` at fractional, periodic sample positions (y, x)."""
    n = s.shape[0]
    y0 = np.floor(y).astype(int); x0 = np.floor(x).astype(int)
    fy = y - y0; fx = x - x0
    y0 %= n; x0 %= n; y1 = (y0 + 1) % n; x1 = (x0 + 1) % n
    return (s[y0, x0] * (1 - fy) * (1 - fx) + s[y0, x1] * (1 - fy) * fx
            + s[y1, x0] * fy * (1 - fx) + s[y1, x1] * fy * fx)



def telemetry(layers, seconds=2.0, rate=500.0, N=9, D=8.2, pix=8, noise_rad=2e-8, seed=1):
    """POL slopes (T, 2, N, N), m/m, mask, rate (Hz) and pitch (m) of ``layers``.

    ``layers`` is a list of (weight, speed m/s, direction deg CCW from +x); a layer of weight w
    has r0 = 0.1 m / w^0.6, so that the weights add as r0^(-5/3).
    """
    rng = np.random.default_rng(seed)
    d = D / N; dx = d / pix; n = 1024
    yy, xx = np.mgrid[0:N * pix, 0:N * pix] * dx + dx / 2
    sub_r = np.hypot((np.arange(N)[:, None] + .5) * d - D / 2, (np.arange(N)[None, :] + .5) * d - D / 2)
    mask = (sub_r <= D / 2 - d / 2 + 1e-9) & (sub_r >= 1.1)
    T = int(seconds * rate)
    out = np.zeros((T, 2, N, N))
    screens = [(screen(n, dx, 0.1 / w ** 0.6, 25.0, rng), w, v, a) for (w, v, a) in layers]
    for t in range(T):
        W = 0
        for s, w, v, a in screens:
            sx = v * np.cos(np.radians(a)) * t / rate / dx
            sy = v * np.sin(np.radians(a)) * t / rate / dx
            W = W + bilinear(s, yy / dx - 0.5 - sy, xx / dx - 0.5 - sx)  # W(x - v t)
        gx = np.diff(W, axis=1) / dx; gy = np.diff(W, axis=0) / dx
        gx = np.pad(gx, ((0, 0), (0, 1)), mode="edge"); gy = np.pad(gy, ((0, 1), (0, 0)), mode="edge")
        out[t, 0] = gx.reshape(N, pix, N, pix).mean(axis=(1, 3))
        out[t, 1] = gy.reshape(N, pix, N, pix).mean(axis=(1, 3))
    out += rng.normal(scale=noise_rad, size=out.shape)
    out[:, :, ~mask] = np.nan
    return out, mask, rate, d


CASES = {
    "single 10 m/s @ 45": [(1.0, 10.0, 45.0)],
    "single 15 m/s @ 200": [(1.0, 15.0, 200.0)],
    "two: 0.6 8 m/s @ 30 + 0.4 16 m/s @ 200": [(0.6, 8.0, 30.0), (0.4, 16.0, 200.0)],
}


def main() -> None:
    results = {}
    for name, layers in CASES.items():
        pol, mask, rate, pitch = telemetry(layers, seconds=4.0 if "two" in name else 2.0, seed=3)
        wind = estimate_wind(pol, mask, rate, pitch)
        report = detect_layers(pol, mask, rate, pitch)
        results[name] = {"speed_m_s": wind.speed_m_s, "direction_deg": wind.direction_deg,
                         "quality": wind.quality, "classification": report.classification,
                         "layers": [(round(layer["speed_m_s"], 2), round(layer["direction_deg"], 1))
                                    for layer in report.layers]}
    print(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
