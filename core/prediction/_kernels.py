"""numba kernels shared by the measurement generator, the fits and the UKF."""

from __future__ import annotations

import math

import numba
import numpy as np
import numpy.typing as npt

from ..physics import FlightModel, _impact_many, _propagate_many, _rk4_step

FloatArray = npt.NDArray[np.float64]


@numba.njit(cache=True)
def _states_at(state, times, h, kd, km, g):  # pragma: no cover - compiled
    """States (K, 9) at ``times`` (K,) ascending, ≥ 0, seconds after ``state`` (9,)."""
    k = times.shape[0]
    out = np.empty((k, 9))
    cur = state.copy()
    t = 0.0
    for j in range(k):
        dt = times[j] - t
        if dt > 0.0:
            steps = int(math.ceil(dt / h - 1e-12))
            hh = dt / steps
            for _ in range(steps):
                _rk4_step(cur, cur, hh, kd, km, g)
            t = times[j]
        for c in range(9):
            out[j, c] = cur[c]
    return out


def states_at(
    state: FloatArray, times: FloatArray, model: FlightModel, h: float = 0.005
) -> FloatArray:
    """States (K, 9) of one flight at ``times`` (K,) ascending, seconds after ``state``."""
    return _states_at(
        np.ascontiguousarray(state, dtype=np.float64),
        np.ascontiguousarray(times, dtype=np.float64),
        float(h),
        *model.params,
    )


@numba.njit(cache=True)
def _cholesky_upper(a, out):  # pragma: no cover - compiled
    """Upper ``U`` with ``a = Uᵀ U`` for a symmetric (n, n) ``a`` into ``out``; False if
    ``a`` is not numerically positive definite (``out`` then undefined)."""
    n = a.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.0
    for j in range(n):
        d = a[j, j]
        for k in range(j):
            d -= out[k, j] * out[k, j]
        if not d > 0.0:
            return False
        r = math.sqrt(d)
        out[j, j] = r
        for i in range(j + 1, n):
            s = 0.5 * (a[j, i] + a[i, j])
            for k in range(j):
                s -= out[k, j] * out[k, i]
            out[j, i] = s / r
    return True


@numba.njit(cache=True)
def _unscented_impact(sigmas, wm, wc, z_i, h, t_max, kd, km, g):  # pragma: no cover
    """Impact of every sigma point (S, 9) and the unscented mean (7,) and covariance (7, 7)
    of ``(x_i, v_i, dt_i)``. Returns ``(status, mean, cov)``: status 0 all points cross,
    1 some do not (mean = centre, covariance from those that do, plain weights),
    2 the centre does not cross."""
    n = sigmas.shape[0]
    times = np.empty(n)
    states = np.empty((n, 9))
    found = np.empty(n, dtype=np.bool_)
    _impact_many(sigmas, z_i, h, t_max, kd, km, g, times, states, found)
    mean = np.zeros(7)
    cov = np.zeros((7, 7))
    if not found[0]:
        return 2, mean, cov
    y = np.empty((n, 7))
    for i in range(n):
        for c in range(6):
            y[i, c] = states[i, c]
        y[i, 6] = times[i]
    n_found = 0
    for i in range(n):
        if found[i]:
            n_found += 1
    status = 0 if n_found == n else 1
    if status == 0:
        for i in range(n):
            for c in range(7):
                mean[c] += wm[i] * y[i, c]
    else:
        for c in range(7):
            mean[c] = y[0, c]
    d = np.empty(7)
    for i in range(n):
        if not found[i]:
            continue
        w = wc[i] if status == 0 else wc[1]
        for c in range(7):
            d[c] = y[i, c] - mean[c]
        for a in range(7):
            for b in range(a, 7):
                cov[a, b] += w * d[a] * d[b]
    for a in range(7):
        for b in range(a):
            cov[a, b] = cov[b, a]
    return status, mean, cov


@numba.njit(cache=True)
def _merwe_sigmas(x, p, scale, out):  # pragma: no cover - compiled
    """Merwe sigma points of ``(x (n,), p (n, n))`` with ``scale = λ + n`` into ``out``
    (2n + 1, n), filterpy's order (centre, + rows of U, − rows of U). False if ``scale p``
    is not numerically positive definite."""
    n = x.shape[0]
    u = np.empty((n, n))
    if not _cholesky_upper(scale * p, u):
        return False
    for c in range(n):
        out[0, c] = x[c]
    for k in range(n):
        for c in range(n):
            out[k + 1, c] = x[c] + u[k, c]
            out[n + k + 1, c] = x[c] - u[k, c]
    return True


@numba.njit(cache=True)
def _unscented_transform(sigmas, wm, wc, noise_cov):  # pragma: no cover - compiled
    """filterpy's ``unscented_transform`` (plain sums, no mean or residual functions):
    ``x = Σ wm σ``, ``P = Σ wc (σ − x)(σ − x)ᵀ + noise_cov``."""
    m, n = sigmas.shape
    x = np.zeros(n)
    for i in range(m):
        for c in range(n):
            x[c] += wm[i] * sigmas[i, c]
    p = noise_cov.copy()
    d = np.empty(n)
    for i in range(m):
        for c in range(n):
            d[c] = sigmas[i, c] - x[c]
        w = wc[i]
        for a in range(n):
            wa = w * d[a]
            for b in range(a, n):
                p[a, b] += wa * d[b]
    for a in range(n):
        for b in range(a):
            p[a, b] = p[b, a]
    return x, p


@numba.njit(cache=True)
def _position_update(sigmas, x, p, wm, wc, z, r):  # pragma: no cover - compiled
    """The unscented update for a measurement that is the position rows (0:3) of the state:
    returns ``(x, P, S, K, y)`` with filterpy's equations."""
    n = x.shape[0]
    m = sigmas.shape[0]
    zp = np.zeros(3)
    for i in range(m):
        for a in range(3):
            zp[a] += wm[i] * sigmas[i, a]
    s = r.copy()
    pxz = np.zeros((n, 3))
    for i in range(m):
        for a in range(3):
            dza = sigmas[i, a] - zp[a]
            for b in range(3):
                s[a, b] += wc[i] * dza * (sigmas[i, b] - zp[b])
            for c in range(n):
                pxz[c, a] += wc[i] * (sigmas[i, c] - x[c]) * dza
    # S⁻¹ by the adjugate (S is 3 × 3), then K = Pxz S⁻¹, x += K y, P −= K S Kᵀ = K Pxzᵀ,
    # spelled out: numba's @ and inv go through BLAS/LAPACK, costly at these sizes
    c00 = s[1, 1] * s[2, 2] - s[1, 2] * s[2, 1]
    c01 = s[1, 2] * s[2, 0] - s[1, 0] * s[2, 2]
    c02 = s[1, 0] * s[2, 1] - s[1, 1] * s[2, 0]
    det = s[0, 0] * c00 + s[0, 1] * c01 + s[0, 2] * c02
    si = np.empty((3, 3))
    si[0, 0], si[1, 0], si[2, 0] = c00 / det, c01 / det, c02 / det
    si[0, 1] = (s[0, 2] * s[2, 1] - s[0, 1] * s[2, 2]) / det
    si[1, 1] = (s[0, 0] * s[2, 2] - s[0, 2] * s[2, 0]) / det
    si[2, 1] = (s[0, 1] * s[2, 0] - s[0, 0] * s[2, 1]) / det
    si[0, 2] = (s[0, 1] * s[1, 2] - s[0, 2] * s[1, 1]) / det
    si[1, 2] = (s[0, 2] * s[1, 0] - s[0, 0] * s[1, 2]) / det
    si[2, 2] = (s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]) / det
    k = np.zeros((n, 3))
    for c in range(n):
        for a in range(3):
            for b in range(3):
                k[c, a] += pxz[c, b] * si[b, a]
    y = z - zp
    x_new = x.copy()
    for c in range(n):
        x_new[c] += k[c, 0] * y[0] + k[c, 1] * y[1] + k[c, 2] * y[2]
    p_new = np.empty((n, n))
    for a in range(n):
        for b in range(a, n):
            v = p[a, b] - (k[a, 0] * pxz[b, 0] + k[a, 1] * pxz[b, 1] + k[a, 2] * pxz[b, 2])
            w = p[b, a] - (k[b, 0] * pxz[a, 0] + k[b, 1] * pxz[a, 1] + k[b, 2] * pxz[a, 2])
            p_new[a, b] = p_new[b, a] = 0.5 * (v + w)
    return x_new, p_new, s, k, y


@numba.njit(cache=True)
def _mahalanobis_sq3(y, s):  # pragma: no cover - compiled
    """``yᵀ S⁻¹ y`` for (3,), (3, 3) by the adjugate; inf when S is singular."""
    a, b, c = s[0, 0], s[0, 1], s[0, 2]
    d, e, f = s[1, 0], s[1, 1], s[1, 2]
    g, h, i = s[2, 0], s[2, 1], s[2, 2]
    c00 = e * i - f * h
    c01 = -(d * i - f * g)
    c02 = d * h - e * g
    det = a * c00 + b * c01 + c * c02
    if not abs(det) > 0.0:
        return np.inf
    inv = np.empty((3, 3))
    inv[0, 0] = c00
    inv[1, 0] = c01
    inv[2, 0] = c02
    inv[0, 1] = -(b * i - c * h)
    inv[1, 1] = a * i - c * g
    inv[2, 1] = -(a * h - b * g)
    inv[0, 2] = b * f - c * e
    inv[1, 2] = -(a * f - c * d)
    inv[2, 2] = a * e - b * d
    q = 0.0
    for r in range(3):
        for col in range(3):
            q += y[r] * inv[r, col] * y[col]
    return q / det


# -- one frame of the UKF in two calls (the live loop's path; the steps above are its parts)
@numba.njit(cache=True)
def _predict_gate(sigmas, dt, h, kd, km, g, wm, wc, q, scale, z, r):  # pragma: no cover
    """``dt`` s ahead from the sigma points (S, 9): the prior ``(x, P)`` (the unscented
    transform of the flown points plus ``q``), its sigma points, and the squared
    Mahalanobis distance of ``z`` (3,) from the predicted position under ``P_pp + r``.
    Returns ``(ok, x, P, sigmas, d²)``; ``ok`` False when ``P`` has no Cholesky factor (the
    caller draws the guarded points)."""
    flown = _propagate_many(sigmas, dt, h, kd, km, g)
    x, p = _unscented_transform(flown, wm, wc, q)
    out = np.empty_like(sigmas)
    ok = _merwe_sigmas(x, p, scale, out)
    s = np.empty((3, 3))
    y = np.empty(3)
    for a in range(3):
        y[a] = z[a] - x[a]
        for b in range(3):
            s[a, b] = p[a, b] + r[a, b]
    return ok, x, p, out, _mahalanobis_sq3(y, s)


@numba.njit(cache=True)
def _update_impact(sigmas, x, p, wm, wc, z, r, scale, z_i, h, t_max, kd, km, g):  # pragma: no cover
    """The update for the position ``z`` (3,) with covariance ``r``, then the impact of the
    posterior's sigma points. Returns ``(code, x, P, sigmas, status, mean, cov)``: code 0
    done (``status, mean, cov`` as :func:`_unscented_impact`), 1 the posterior is not
    finite, 2 it has no Cholesky factor (the caller draws the guarded points and flies
    them)."""
    x1, p1, _s, _k, _y = _position_update(sigmas, x, p, wm, wc, z, r)
    post = np.empty_like(sigmas)
    mean = np.zeros(7)
    cov = np.zeros((7, 7))
    total = 0.0
    for a in range(x1.shape[0]):
        total += x1[a]
        for b in range(x1.shape[0]):
            total += p1[a, b]
    if not math.isfinite(total):
        return 1, x1, p1, post, 0, mean, cov
    if not _merwe_sigmas(x1, p1, scale, post):
        return 2, x1, p1, post, 0, mean, cov
    status, mean, cov = _unscented_impact(post, wm, wc, z_i, h, t_max, kd, km, g)
    return 0, x1, p1, post, status, mean, cov
