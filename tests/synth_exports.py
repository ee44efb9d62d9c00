"""Synthetic test-machine exports for the lab tests: a known modulus, noise, a toe and a soft tail.

The curve in stress/strain: a quadratic toe up to ``toe`` (tangent to the line where it ends),
the line ``E (eps - toe/2)`` up to ``lin_end``, then an exponential softening whose slope starts
at E; Gaussian noise of ``noise`` times the peak stress.  :func:`recorded` adds what a machine
records around it (slack, a post-break tail, a coarse load cell), :func:`ductile` is a linear
region and a long plateau.  Writers produce the file shapes of printer/tensile.py: Instron
Bluehill, MTS TestSuite and generic CSV.
"""

from __future__ import annotations

import numpy as np

LBF = 4.4482216152605


def curve(E=1200.0, gauge=50.0, area=40.0, n=1200, strain_max=0.05, toe=0.004, lin_end=0.02, d0=0.01,
          noise=0.002, seed=0, rate_mm_s=0.05):
    """(time s, extension mm, force N)."""
    eps = np.linspace(0.0, strain_max, n)
    sig = np.where(eps < toe, E * eps ** 2 / (2 * toe), E * (eps - toe / 2))
    tail = eps > lin_end
    sig[tail] = E * (lin_end - toe / 2) + E * d0 * (1 - np.exp(-(eps[tail] - lin_end) / d0))
    sig = sig + np.random.default_rng(seed).normal(0.0, noise * sig.max(), n)
    ext = eps * gauge
    return ext / rate_mm_s, ext, sig * area


def bluehill(path, t, ext, force, label="S1"):
    """Instron Bluehill 'Results Table' export: metadata lines, quoted header, units in parentheses."""
    lines = ['"Results Table 1"', f'"Specimen label","{label}"', '"Sample ID","lab-test"',
             '"Test date","12/12/2026"', "",
             '"Time","Extension","Load"', '"(s)","(mm)","(N)"']
    lines += [f'"{a:.5f}","{b:.6f}","{c:.5f}"' for a, b, c in zip(t, ext, force)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def mts(path, t, ext, force):
    """MTS TestSuite export: name/value metadata, header, bare units row; kN here."""
    lines = ['"Test Run Name:","Specimen 3"', '"Station:","MTS 4/ML"', "",
             '"Time","Crosshead","Load"', '"sec","mm","kN"']
    lines += [f'"{a:.4f}","{b:.6f}","{c / 1000:.8f}"' for a, b, c in zip(t, ext, force)]
    path.write_text("\r\n".join(lines) + "\r\n", encoding="utf-8")
    return path


def generic(path, t, ext, force, *, imperial=False, decimal_comma=False):
    """Header with units in the names; inches and lbf, or semicolons with decimal commas."""
    if imperial:
        head = "Elapsed Time (s),Displacement (in),Force (lbf)"
        rows = [f"{a:.4f},{b / 25.4:.7f},{c / LBF:.5f}" for a, b, c in zip(t, ext, force)]
        sep = "\n"
    elif decimal_comma:
        head = "Zeit;Displacement [mm];Force [kN]"
        rows = [f"{a:.4f};{b:.6f};{c / 1000:.8f}".replace(".", ",") for a, b, c in zip(t, ext, force)]
        sep = "\n"
    else:
        head = "time,displacement,force\ns,mm,N"
        rows = [f"{a:.4f},{b:.6f},{c:.5f}" for a, b, c in zip(t, ext, force)]
        sep = "\n"
    path.write_text(head + sep + sep.join(rows) + sep, encoding="utf-8")
    return path


def recorded(E=1200.0, gauge=50.0, area=40.0, n=1200, slack=0.0, tail=0, step=None, noise=0.002, seed=0,
             toe=0.004):
    """(time s, extension mm, force N) of :func:`curve` as a machine records a real run: ``slack``
    (strain) of unloaded travel before the specimen takes load, ``tail`` samples of ~zero load
    after it breaks at the end of the curve, and the load rounded to a load cell's ``step`` (N)."""
    _, ext, force = curve(E=E, gauge=gauge, area=area, n=n, noise=noise, seed=seed, toe=toe)
    dx = ext[1] - ext[0]
    rng = np.random.default_rng(seed + 1)
    sigma = noise * force.max()
    n_slack = round(float(slack * gauge / dx))
    ext = np.concatenate([np.arange(n_slack) * dx, ext + n_slack * dx])
    ext = np.concatenate([ext, ext[-1] + dx * np.arange(1, tail + 1)])
    force = np.concatenate([rng.normal(0.0, sigma, n_slack), force, rng.normal(0.0, sigma, tail)])
    if step:
        force = np.round(force / step) * step
    return ext / 0.05, ext, force


def ductile(E=1200.0, gauge=25.0, area=10.0, n=1000, yield_strain=0.01, hardening=5.0, strain_max=0.2,
            noise_n=0.5, seed=3):
    """(time, extension, force): linear to ``yield_strain``, then a long plateau of slope
    ``hardening`` MPa (a ductile foam), with Gaussian noise of ``noise_n`` N."""
    eps = np.linspace(0.0, strain_max, n)
    sig = np.where(eps < yield_strain, E * eps, E * yield_strain + hardening * (eps - yield_strain))
    force = sig * area + np.random.default_rng(seed).normal(0.0, noise_n, n)
    return eps * gauge / 0.05, eps * gauge, force
