"""A slip simulator grounded in terramechanics, for the data the thesis lacks.

No rover logs ship with the thesis, so the "Lafarge" prior, the rover drives,
the sled test and the embedded default's logs are simulated. The physics is
the classical wheel/track-terrain model of Bekker and Wong:

* **Thrust** (Janosi and Hanamoto's shear stress - shear displacement law,
  integrated over a contact patch of length ``L``; Wong 2008, section 2.4):

  ``F(i) = (A c + W cos(theta) tan(phi)) * g(i)``,
  ``g(i) = 1 - K / (i L) * (1 - exp(-i L / K))``,

  with slip ``i``, contact area ``A``, cohesion ``c``, internal friction angle
  ``phi``, shear deformation modulus ``K`` and normal load ``W cos(theta)``.
* **Motion resistance** from compaction and rolling, as a coefficient on the
  normal load: ``R = f_r W cos(theta)`` (Bekker 1969; Wong 2008, section 2.2).
* **Load**: the slope's weight component plus an optional drawbar load ``D``
  (the thesis's sled, section 5.1): ``W sin(theta) + D``.

The measured slip is the ``i`` that balances ``F(i) = W sin(theta) + R + D``.
Dividing by ``W cos(theta)``:

  ``(c'/cos(theta) + tan(phi)) g(i) = tan(theta) + f_r + d / cos(theta)``,

with the dimensionless ``c' = A c / W`` and ``d = D / W``. ``g`` grows
monotonically from 0 to ``g(1) = 1 - (1 - exp(-L/K)) K / L``; when the right
side exceeds the thrust at 100 % slip the wheel is immobilised (slip 1). The
equation is solved by vectorised bisection. Because ``g`` saturates, the
slip stays low on gentle slopes and then climbs steeply: the shape of the
thesis's Lafarge data (figure 4-3: low slip up to about 20 degrees, then
towards 100 % by about 35 degrees on sand). Gravel and bedrock have larger
friction, smaller ``K`` (stiffer) and smaller resistance, so their slip stays
low much longer.

**Sinkage** (millimetres, as the thesis reports it) follows Bekker's
pressure-sinkage law ``p = (k_c/b + k_phi) z^n``: under the normal load
``W cos(theta)`` the static sinkage scales as ``cos(theta)^(1/n)``; slip adds
sinkage by Lyasko's slip-sinkage factor ``(1 + i) / (1 - 0.5 i)`` (Lyasko
2010). **Roughness** is the RMS height deviation of the stereo depth map in
millimetres: a per-terrain level with log-normal scatter (the thesis found it
noisy and uncorrelated with slip, 4.1.4, and so is ours).

Measurement noise is Gaussian on slip (visual-odometry error) with a standard
deviation ``noise_abs + noise_rel * i``, clipped to the valid range [-1, 1].

Parameters are effective values chosen to reproduce the thesis's curves,
not measured soil constants; the nominal soil values they stand for are
given for comparison (Wong 2008, table 2.3: dry sand ``phi`` = 28 deg,
``c`` = 1.0 kPa, ``n`` = 1.1; ``K`` of sand about 1-2.5 cm). The effective
friction of sand here is higher than 28 degrees because a rover with grousers
also mobilises cohesion and soil-on-soil shear below the grousers.

References
----------
- Z. Janosi and B. Hanamoto (1961), "The analytical determination of drawbar
  pull as a function of slip for tracked vehicles in deformable soils",
  Proc. 1st Int. Conf. on Terrain-Vehicle Systems (ISTVS), Turin.
- M. G. Bekker (1969), *Introduction to Terrain-Vehicle Systems*,
  University of Michigan Press.
- J. Y. Wong (2008), *Theory of Ground Vehicles*, 4th ed., Wiley (chapter 2).
- M. Lyasko (2010), "Slip sinkage effect in soil-vehicle mechanics",
  Journal of Terramechanics 47(1).
- The thesis (seed), sections 4.1.2-4.1.4 and 5.1, for the target shapes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

__all__ = [
    "TerrainMechanics",
    "TERRAIN_MECHANICS",
    "CSA_MECHANICS",
    "traction_ratio",
    "equilibrium_slip",
    "simulate_samples",
    "ramp_drives",
    "lafarge_log",
    "csa_log",
    "CSA_MAX_SLOPE",
    "sled_readings",
    "LAFARGE_SEED",
    "simulator_curves",
]


@dataclass(frozen=True)
class TerrainMechanics:
    """Effective terramechanics parameters of one terrain type.

    Attributes:
        tan_phi: tangent of the effective internal friction angle.
        cohesion_ratio: ``c' = A c / W`` (cohesive thrust over weight).
        shear_ratio: ``L / K`` (contact length over shear deformation modulus).
        rolling_resistance: ``f_r``, motion resistance over normal load.
        sinkage_mm: static sinkage on level ground, millimetres.
        sinkage_n: Bekker's sinkage exponent ``n``.
        roughness_mm: typical RMS height deviation of the terrain, millimetres.
        noise_abs: slip measurement noise (standard deviation, fraction).
        noise_rel: extra noise per unit of slip.
    """

    tan_phi: float
    cohesion_ratio: float
    shear_ratio: float
    rolling_resistance: float
    sinkage_mm: float
    sinkage_n: float
    roughness_mm: float
    noise_abs: float = 0.008
    noise_rel: float = 0.02


#: The "Lafarge" site (the thesis's prior): sand is soft and slips past about
#: 20 degrees; gravel and bedrock are stiffer.
TERRAIN_MECHANICS: dict[str, TerrainMechanics] = {
    "sand": TerrainMechanics(0.80, 0.21, 10.0, 0.21, 8.0, 1.1, 4.0),
    "gravel": TerrainMechanics(0.95, 0.18, 14.0, 0.12, 3.0, 0.9, 15.0),
    "bedrock": TerrainMechanics(1.00, 0.15, 30.0, 0.05, 0.5, 0.8, 8.0),
}

#: The CSA Mars Yard (figure 5-7): the same types behave differently there
#: (softer sand, looser gravel), so a Lafarge prior must adapt.
CSA_MECHANICS: dict[str, TerrainMechanics] = {
    "sand": replace(TERRAIN_MECHANICS["sand"], tan_phi=0.74, rolling_resistance=0.24),
    "gravel": replace(TERRAIN_MECHANICS["gravel"], tan_phi=0.85, rolling_resistance=0.15),
    "bedrock": TERRAIN_MECHANICS["bedrock"],
}

#: Seed of the shipped "Lafarge" prior (chosen so that, with N = 20, sand's
#: thresholds are the thesis's L2M 19 and M2H 21; see scripts/make_lafarge_prior.py).
LAFARGE_SEED = 3


def _shear_curve(i: np.ndarray, a: float) -> np.ndarray:
    """g(i) = 1 - (1 - exp(-a i)) / (a i), with g(0) = 0."""
    ai = np.maximum(np.asarray(i, dtype=np.float64) * a, 1e-12)
    return 1.0 - (-np.expm1(-ai)) / ai


def traction_ratio(slip: np.ndarray, mech: TerrainMechanics, slope_deg: np.ndarray) -> np.ndarray:
    """Gross thrust over normal load at ``slip`` on ``slope_deg``: the left
    side of the balance, ``(c'/cos(theta) + tan(phi)) g(i)``."""
    cos = np.cos(np.radians(slope_deg))
    return (mech.cohesion_ratio / cos + mech.tan_phi) * _shear_curve(slip, mech.shear_ratio)


def equilibrium_slip(
    slope_deg: np.ndarray, mech: TerrainMechanics, drawbar_ratio: float | np.ndarray = 0.0
) -> np.ndarray:
    """The slip (0..1) at which thrust balances slope load, resistance and a
    drawbar load ``d = D / W``; 1 where even full slip cannot (immobilised).

    Args:
        slope_deg: slopes in degrees, any shape.
        mech: the terrain's parameters.
        drawbar_ratio: extra drawbar pull over weight (the sled), broadcastable.

    Returns:
        Noise-free slip, same shape as ``slope_deg``.

    Example:
        >>> s = equilibrium_slip(np.array([5.0, 20.0, 35.0]), TERRAIN_MECHANICS["sand"])
        >>> bool(s[0] < 0.1 and s[2] > 0.7)
        True
    """
    theta = np.radians(np.asarray(slope_deg, dtype=np.float64))
    cos = np.cos(theta)
    need = np.tan(theta) + mech.rolling_resistance + np.asarray(drawbar_ratio) / cos
    have_coef = mech.cohesion_ratio / cos + mech.tan_phi
    target = np.broadcast_to(need / have_coef, theta.shape).copy()
    lo = np.zeros_like(target)
    hi = np.ones_like(target)
    for _ in range(50):  # bisection on the monotone g: 2^-50 is far below any noise
        mid = 0.5 * (lo + hi)
        up = _shear_curve(mid, mech.shear_ratio) < target
        lo = np.where(up, mid, lo)
        hi = np.where(up, hi, mid)
    slip = 0.5 * (lo + hi)
    slip = np.where(target >= _shear_curve(np.ones(1), mech.shear_ratio), 1.0, slip)
    return np.where(target <= 0, 0.0, slip)


def simulate_samples(
    terrain: str,
    pitch: np.ndarray,
    rng: np.random.Generator,
    mechanics: dict[str, TerrainMechanics] | None = None,
    drawbar_ratio: float = 0.0,
) -> dict[str, np.ndarray]:
    """Noisy slip, sinkage and roughness readings for ``pitch`` (degrees).

    Returns:
        dict with ``slip`` (fraction, clipped to [-1, 1]), ``sinkage`` (mm,
        >= 0) and ``roughness`` (mm, >= 0), each shaped like ``pitch``.
    """
    mech = (mechanics or TERRAIN_MECHANICS)[terrain]
    pitch = np.asarray(pitch, dtype=np.float64)
    true = equilibrium_slip(np.abs(pitch), mech, drawbar_ratio)
    sd = mech.noise_abs + mech.noise_rel * true
    slip = np.clip(true + rng.normal(0.0, 1.0, pitch.shape) * sd, -1.0, 1.0)
    cos = np.cos(np.radians(pitch))
    i = np.clip(true, 0.0, 0.999)
    sink = mech.sinkage_mm * cos ** (1.0 / mech.sinkage_n) * (1 + i) / (1 - 0.5 * i)
    sink = np.maximum(sink * rng.lognormal(0.0, 0.25, pitch.shape), 0.0)
    rough = mech.roughness_mm * rng.lognormal(0.0, 0.4, pitch.shape)
    return {"slip": slip, "sinkage": sink, "roughness": rough}


def ramp_drives(
    terrain: str,
    n_drives: int,
    max_slope: float,
    rng: np.random.Generator,
    step: float = 0.25,
    t0: float = 0.0,
    mechanics: dict[str, TerrainMechanics] | None = None,
) -> dict[str, np.ndarray]:
    """Drives up ramps from 0 to ``max_slope`` degrees, one reading per second.

    Each drive climbs in steps of about ``step`` degrees with a little jitter,
    so every 1-degree bin gets about ``1/step`` readings per drive.

    Returns:
        dict of columns ``time, terrain, pitch, slip, sinkage, roughness``.
    """
    per = int(round(max_slope / step))
    base = np.tile(np.arange(per) * step, n_drives)
    pitch = np.clip(base + rng.uniform(0, step, base.shape), 0.0, max_slope - 1e-9)
    sim = simulate_samples(terrain, pitch, rng, mechanics)
    time = t0 + np.arange(pitch.size, dtype=np.float64)
    return {"time": time, "terrain": np.full(pitch.size, terrain, dtype=object), "pitch": pitch, **sim}


def _concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def lafarge_log(seed: int = LAFARGE_SEED, drives_per_terrain: int = 30, max_slope: float = 34.0) -> dict:
    """The simulated "Lafarge" campaign: ramp drives on bedrock, gravel and
    sand (30 drives of 0..34 degrees each, about 120 readings per bin), the
    data the thesis's rover was pre-trained with (chapter 5)."""
    rng = np.random.default_rng(seed)
    parts, t = [], 0.0
    for terrain in ("bedrock", "gravel", "sand"):
        part = ramp_drives(terrain, drives_per_terrain, max_slope, rng, t0=t)
        t = part["time"][-1] + 60.0
        parts.append(part)
    return _concat(parts)


#: Highest slopes driven per terrain at the CSA Mars Yard (thesis 4.1.2: few
#: sand and gravel slopes above 20 degrees, almost no bedrock above 5).
CSA_MAX_SLOPE = {"sand": 24.0, "gravel": 32.0, "bedrock": 6.0}


def csa_log(seed: int = 1, n_drives: int = 6, max_slopes: dict[str, float] | None = None) -> dict:
    """Simulated CSA Mars Yard drives (figure 5-7): the terrains take turns,
    each drive a ramp to a random top slope (60-100 % of the terrain's
    :data:`CSA_MAX_SLOPE`), on the CSA mechanics."""
    rng = np.random.default_rng(seed)
    tops = {**CSA_MAX_SLOPE, **(max_slopes or {})}
    parts, t = [], 0.0
    for k in range(n_drives):
        for terrain in ("sand", "gravel", "bedrock"):
            top = float(rng.uniform(0.6, 1.0) * tops[terrain])
            part = ramp_drives(terrain, 1, top, rng, step=0.1, t0=t, mechanics=CSA_MECHANICS)
            t = part["time"][-1] + 30.0
            parts.append(part)
    return _concat(parts)


def sled_readings(
    n: int = 13, seed: int = 0, low: float = 6.0, high: float = 6.4, drawbar_ratio: float = 0.35
) -> dict:
    """The sled test's readings (thesis 5.1): sand at 6.0-6.4 degrees while
    pulling a weighted sled (drawbar pull ``d = D / W``), so the slip is well
    above 20 % on a slope that normally gives about 7 %."""
    rng = np.random.default_rng(seed)
    pitch = rng.uniform(low, high, n)
    sim = simulate_samples("sand", pitch, rng, drawbar_ratio=drawbar_ratio)
    time = 314.0 + np.arange(n, dtype=np.float64)  # the first reading at 5:14
    return {"time": time, "terrain": np.full(n, "sand", dtype=object), "pitch": pitch, **sim}


def simulator_curves(seed: int = 0, mechanics: dict | None = None, n_readings: int = 300) -> tuple[dict, dict]:
    """What :func:`asas_torch.viz.traffic.plot_simulator_curves` draws: per
    terrain the noise-free equilibrium slip on 0-45 degrees (``(slopes,
    slip)``) and ``n_readings`` noisy readings at uniform slopes (``(pitch,
    slip)``)."""
    mech = mechanics or TERRAIN_MECHANICS
    rng = np.random.default_rng(seed)
    slopes = np.linspace(0, 45, 451)
    curves, readings = {}, {}
    for name, m in mech.items():
        curves[name] = (slopes, equilibrium_slip(slopes, m))
        pts = rng.uniform(0, 45, n_readings)
        readings[name] = (pts, simulate_samples(name, pts, rng, mech)["slip"])
    return curves, readings
