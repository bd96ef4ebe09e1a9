"""The LEAN lobe in the neutral shader notation of :mod:`leanbake.shaders.codegen`.

Numerics follow :mod:`leanbake.shading` (the numpy reference), in 32-bit float:

* ``Sigma`` is projected onto the positive semi-definite cone in closed form:
  with eigenvalues ``lam1 >= lam2`` (``m +- r``), ``lam1 <= 0`` gives 0 and
  ``lam2 < 0 < lam1`` gives ``lam1 v1 v1^T = (Sigma - lam2 I) lam1 / (2 r)``;
* ``S = Sigma + I/s`` is inverted in closed form (adjugate over det), with
  det bounded below by ``(1/s) (tr S - 1/s)``, which det(P + I/s) always
  exceeds for PSD P, so rounding can never make it zero or negative;
* the exponent is ``w^T S^-1 w / h.z^2`` with the bounded ``w = h.xy - B h.z``
  and D is evaluated as exp(log D), so h.z -> 0 gives 0 (never inf/inf);
* h.z <= 0 (and NaN) gives 0; h.z is otherwise kept >= 1e-12, where the
  lobe is exp(-1e24 ...) = 0 for any slope a bake can hold;
* the results are finite for s from 1 to 1e6 (tested on the GPU).
"""

from __future__ import annotations

LOBE = """\
const LEANBAKE_LOG_2PI: f32 = 1.8378770664093453;
const LEANBAKE_SQRT_2PI: f32 = 2.5066282746310002;
const LEANBAKE_HZ_MIN: f32 = 1.0e-12;

// Sigma = M - B B^T (slope covariance) from the filtered moments.
fn leanbake_covariance(B: v2, Mxx: f32, Mxy: f32, Myy: f32) -> m2 {
    let cxy: f32 = Mxy - B.x * B.y;
    return m2(Mxx - B.x * B.x, cxy, cxy, Myy - B.y * B.y);
}

// psd(Sigma) + I/s as (S.xx, S.xy, S.yy): the covariance a lobe is shaded with.
fn leanbake_total_covariance(Sigma: m2, s: f32) -> v3 {
    let a: f32 = Sigma[0][0];
    let b: f32 = 0.5 * (Sigma[0][1] + Sigma[1][0]);
    let c: f32 = Sigma[1][1];
    let m: f32 = 0.5 * (a + c);
    let r: f32 = length(v2(0.5 * (a - c), b));
    let lam1: f32 = m + r;
    let lam2: f32 = m - r;
    if (lam1 <= 0.0) {
        a = 0.0;
        b = 0.0;
        c = 0.0;
    } else if (lam2 < 0.0) {
        let k: f32 = lam1 / (2.0 * r);
        a = (a - lam2) * k;
        b = b * k;
        c = (c - lam2) * k;
    }
    let e: f32 = 1.0 / s;
    return v3(a + e, b, c + e);
}

// D(h) in 1/sr of the slope-space Gaussian lobe (centre B, Sigma + I/s): P(ht) / h.z^4.
fn leanbake_lobe_ndf(B: v2, Sigma: m2, h: v3, s: f32) -> f32 {
    let hn: v3 = normalize(h);
    if (!(hn.z > 0.0)) {
        return 0.0;
    }
    let S: v3 = leanbake_total_covariance(Sigma, s);
    let e: f32 = 1.0 / s;
    let det: f32 = max(S.x * S.z - S.y * S.y, e * (S.x + S.z - e));
    let hz: f32 = max(hn.z, LEANBAKE_HZ_MIN);
    let w: v2 = hn.xy - B * hz;
    let q: f32 = max(S.z * w.x * w.x - 2.0 * S.y * w.x * w.y + S.x * w.y * w.y, 0.0) / det;
    return exp(-0.5 * q / (hz * hz) - LEANBAKE_LOG_2PI - 0.5 * log(det) - 4.0 * log(hz));
}

// Complementary error function (Numerical Recipes' erfcc, fractional error < 1.2e-7).
fn leanbake_erfc(x: f32) -> f32 {
    let z: f32 = abs(x);
    let t: f32 = 1.0 / (1.0 + 0.5 * z);
    let p: f32 = -z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418 + t * (
        -0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587 + t * (
        -0.82215223 + t * 0.17087277))))))));
    let r: f32 = t * exp(p);
    if (x >= 0.0) {
        return r;
    }
    return 2.0 - r;
}

// Smith masking G1(w) = 1 / (1 + Lambda) of the lobe; S = leanbake_total_covariance(Sigma, s).
fn leanbake_smith_g1(w: v3, B: v2, S: v3) -> f32 {
    let wn: v3 = normalize(w);
    if (!(wn.z > 0.0)) {
        return 0.0;
    }
    let sin_t: f32 = length(wn.xy);
    if (!(sin_t > 0.0)) {
        return 1.0;
    }
    let dir: v2 = wn.xy / sin_t;
    let m: f32 = -dot(B, dir);
    let sg: f32 = sqrt(S.x * dir.x * dir.x + 2.0 * S.y * dir.x * dir.y + S.z * dir.y * dir.y);
    let cot: f32 = wn.z / sin_t;
    let z: f32 = (cot - m) / sg;
    let tail: f32 = sg * (exp(-0.5 * z * z) / LEANBAKE_SQRT_2PI - z * 0.5 * leanbake_erfc(z * 0.7071067811865476));
    return 1.0 / (1.0 + max(tail, 0.0) / cot);
}

// The specular BRDF D F G / (4 l.z v.z) in 1/sr: Schlick F with f0, separable Smith G.
fn leanbake_lobe_specular(B: v2, Sigma: m2, l: v3, v: v3, s: f32, f0: f32) -> f32 {
    let ln: v3 = normalize(l);
    let vn: v3 = normalize(v);
    if (!(ln.z > 0.0) || !(vn.z > 0.0)) {
        return 0.0;
    }
    let h: v3 = normalize(ln + vn);
    let x: f32 = 1.0 - clamp(dot(ln, h), 0.0, 1.0);
    let x2: f32 = x * x;
    let f: f32 = f0 + (1.0 - f0) * x2 * x2 * x;
    let S: v3 = leanbake_total_covariance(Sigma, s);
    let g: f32 = leanbake_smith_g1(ln, B, S) * leanbake_smith_g1(vn, B, S);
    return leanbake_lobe_ndf(B, Sigma, h, s) * f * g / (4.0 * ln.z * vn.z);
}
"""
