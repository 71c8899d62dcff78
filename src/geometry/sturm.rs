//! Real roots of a polynomial of degree ≤ 10 by Sturm-sequence bisection and safeguarded Newton
//! refinement (the approach of PoseLib's `misc/sturm.h`), all on the stack.

/// Highest degree handled (the five-point solver's determinant is degree 10).
pub const MAX_DEGREE: usize = 10;
const N: usize = MAX_DEGREE + 1;
/// Leading coefficients below this fraction of the largest one are treated as zero.
const ZERO_LEADING_REL: f64 = 1e-15;
/// A remainder this small relative to its dividend ends the Sturm sequence (repeated roots).
const ZERO_REMAINDER_REL: f64 = 1e-13;
/// Relative interval width at which bisection stops splitting a cluster of roots.
const CLUSTER_WIDTH_REL: f64 = 1e-12;
const MAX_BISECTION_DEPTH: usize = 80;
const MAX_NEWTON_STEPS: usize = 100;

/// Writes the distinct real roots of `Σ coeffs[i] xⁱ` (ascending, at most `MAX_DEGREE + 1`
/// coefficients) into `roots`, in ascending order, and returns their number. Non-finite or
/// all-zero coefficients give no roots.
pub fn real_roots(coeffs: &[f64], roots: &mut [f64; MAX_DEGREE]) -> usize {
    if coeffs.is_empty() || coeffs.len() > N || coeffs.iter().any(|c| !c.is_finite()) {
        return 0;
    }
    let max_abs = coeffs.iter().fold(0.0f64, |m, c| m.max(c.abs()));
    if max_abs == 0.0 {
        return 0;
    }
    let mut deg = coeffs.len() - 1;
    while deg > 0 && coeffs[deg].abs() <= ZERO_LEADING_REL * max_abs {
        deg -= 1;
    }
    if deg == 0 {
        return 0;
    }
    let mut p = [0.0; N];
    for i in 0..=deg {
        p[i] = coeffs[i] / coeffs[deg];
    }
    let seq = SturmSequence::new(&p, deg);
    let bound = 1.0 + p[..deg].iter().fold(0.0f64, |m, c| m.max(c.abs()));

    let mut found = 0;
    // Intervals (lo, hi] with their sign-change counts; depth-first, low half first.
    let mut stack = [(0.0, 0.0, 0usize, 0usize, 0usize); 2 * MAX_BISECTION_DEPTH];
    let mut top = 0;
    stack[top] = (
        -bound,
        bound,
        seq.sign_changes(-bound),
        seq.sign_changes(bound),
        0,
    );
    top += 1;
    while top > 0 && found < MAX_DEGREE {
        top -= 1;
        let (lo, hi, v_lo, v_hi, depth) = stack[top];
        let count = v_lo.saturating_sub(v_hi);
        if count == 0 {
            continue;
        }
        if count == 1 {
            roots[found] = refine_root(&p, deg, lo, hi);
            found += 1;
            continue;
        }
        let mid = 0.5 * (lo + hi);
        if hi - lo <= CLUSTER_WIDTH_REL * (1.0 + mid.abs())
            || depth >= MAX_BISECTION_DEPTH
            || top + 2 > stack.len()
        {
            roots[found] = mid;
            found += 1;
            continue;
        }
        let v_mid = seq.sign_changes(mid);
        // Push the high half first so the low half is processed first (ascending output).
        stack[top] = (mid, hi, v_mid, v_hi, depth + 1);
        stack[top + 1] = (lo, mid, v_lo, v_mid, depth + 1);
        top += 2;
    }
    roots[..found].sort_by(f64::total_cmp);
    found
}

/// `p0 = p, p1 = p', p_{k+1} = -rem(p_{k-1}, p_k)`, each scaled by a positive factor.
struct SturmSequence {
    polys: [[f64; N]; N],
    degs: [usize; N],
    len: usize,
}

impl SturmSequence {
    fn new(p: &[f64; N], deg: usize) -> Self {
        let mut s = Self {
            polys: [[0.0; N]; N],
            degs: [0; N],
            len: 2,
        };
        s.polys[0] = *p;
        s.degs[0] = deg;
        for (i, c) in p.iter().enumerate().take(deg + 1).skip(1) {
            s.polys[1][i - 1] = i as f64 * c;
        }
        s.degs[1] = deg - 1;
        normalize_leading(&mut s.polys[1], deg - 1);
        while s.len < N && s.degs[s.len - 1] > 0 {
            let (a, da) = (s.polys[s.len - 2], s.degs[s.len - 2]);
            let (b, db) = (s.polys[s.len - 1], s.degs[s.len - 1]);
            let mut r = a;
            // Long division; r keeps the remainder in its low `db` coefficients.
            for k in (db..=da).rev() {
                let q = r[k] / b[db];
                for j in 0..=db {
                    r[k - db + j] -= q * b[j];
                }
            }
            let a_max = a[..=da].iter().fold(0.0f64, |m, c| m.max(c.abs()));
            let mut dr = db - 1;
            let r_max = r[..db].iter().fold(0.0f64, |m, c| m.max(c.abs()));
            if r_max <= ZERO_REMAINDER_REL * a_max {
                break;
            }
            while dr > 0 && r[dr].abs() <= ZERO_LEADING_REL * r_max {
                dr -= 1;
            }
            let mut next = [0.0; N];
            for j in 0..=dr {
                next[j] = -r[j];
            }
            normalize_leading(&mut next, dr);
            s.polys[s.len] = next;
            s.degs[s.len] = dr;
            s.len += 1;
        }
        s
    }

    fn sign_changes(&self, x: f64) -> usize {
        let mut changes = 0;
        let mut last = 0.0f64;
        for k in 0..self.len {
            let v = horner(&self.polys[k], self.degs[k], x);
            if v != 0.0 {
                if last != 0.0 && (v > 0.0) != (last > 0.0) {
                    changes += 1;
                }
                last = v;
            }
        }
        changes
    }
}

fn normalize_leading(p: &mut [f64; N], deg: usize) {
    let lead = p[deg].abs();
    if lead > 0.0 {
        for c in p[..=deg].iter_mut() {
            *c /= lead;
        }
    }
}

#[inline]
fn horner(p: &[f64; N], deg: usize, x: f64) -> f64 {
    let mut v = p[deg];
    for i in (0..deg).rev() {
        v = v * x + p[i];
    }
    v
}

/// Value and derivative at x.
#[inline]
fn horner_with_derivative(p: &[f64; N], deg: usize, x: f64) -> (f64, f64) {
    let mut v = p[deg];
    let mut d = 0.0;
    for i in (0..deg).rev() {
        d = d * x + v;
        v = v * x + p[i];
    }
    (v, d)
}

/// The single root of `p` in `(lo, hi]`: Newton steps kept inside a shrinking sign bracket.
fn refine_root(p: &[f64; N], deg: usize, lo: f64, hi: f64) -> f64 {
    let f_lo = horner(p, deg, lo);
    let f_hi = horner(p, deg, hi);
    if f_hi == 0.0 {
        return hi;
    }
    if f_lo.signum() == f_hi.signum() {
        // An even-multiplicity root: no bracket; Newton from the middle, clamped to the interval.
        let mut x = 0.5 * (lo + hi);
        for _ in 0..MAX_NEWTON_STEPS {
            let (f, d) = horner_with_derivative(p, deg, x);
            if d == 0.0 || f == 0.0 {
                break;
            }
            let next = (x - f / d).clamp(lo, hi);
            if (next - x).abs() <= f64::EPSILON * (1.0 + x.abs()) {
                return next;
            }
            x = next;
        }
        return x;
    }
    // (neg, pos): p(neg) < 0 < p(pos).
    let (mut neg, mut pos) = if f_lo < 0.0 { (lo, hi) } else { (hi, lo) };
    let mut x = 0.5 * (lo + hi);
    for _ in 0..MAX_NEWTON_STEPS {
        let (f, d) = horner_with_derivative(p, deg, x);
        if f == 0.0 {
            return x;
        }
        if f < 0.0 {
            neg = x;
        } else {
            pos = x;
        }
        let (a, b) = if neg < pos { (neg, pos) } else { (pos, neg) };
        let newton = if d != 0.0 { x - f / d } else { f64::NAN };
        let next = if newton > a && newton < b {
            newton
        } else {
            0.5 * (a + b)
        };
        if (next - x).abs() <= 2.0 * f64::EPSILON * (1.0 + x.abs())
            || b - a <= f64::EPSILON * (1.0 + x.abs())
        {
            return next;
        }
        x = next;
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Ascending coefficients of Π (x - r).
    fn from_roots(rs: &[f64]) -> Vec<f64> {
        let mut c = vec![1.0];
        for r in rs {
            let mut next = vec![0.0; c.len() + 1];
            for (i, ci) in c.iter().enumerate() {
                next[i + 1] += ci;
                next[i] -= r * ci;
            }
            c = next;
        }
        c
    }

    #[test]
    fn finds_all_roots_of_a_degree_ten_polynomial() {
        let rs = [-7.5, -3.0, -1.2, -0.4, 0.01, 0.3, 1.1, 2.0, 4.4, 9.0];
        let mut out = [0.0; MAX_DEGREE];
        let n = real_roots(&from_roots(&rs), &mut out);
        assert_eq!(n, 10);
        for (a, b) in out.iter().zip(rs.iter()) {
            // Well-separated simple roots: Newton converges to a few ulps of the coefficients' error.
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
    }

    #[test]
    fn ignores_complex_roots() {
        // (x² + 1)(x - 2)(x + 3)
        let c = [-6.0, 1.0, -5.0, 1.0, 1.0];
        let mut out = [0.0; MAX_DEGREE];
        let n = real_roots(&c, &mut out);
        assert_eq!(n, 2);
        assert!((out[0] + 3.0).abs() < 1e-12 && (out[1] - 2.0).abs() < 1e-12);
    }

    #[test]
    fn degenerate_inputs_give_no_roots() {
        let mut out = [0.0; MAX_DEGREE];
        assert_eq!(real_roots(&[], &mut out), 0);
        assert_eq!(real_roots(&[0.0, 0.0], &mut out), 0);
        assert_eq!(real_roots(&[1.0, f64::NAN], &mut out), 0);
        assert_eq!(real_roots(&[5.0], &mut out), 0);
    }

    #[test]
    fn double_root_is_reported_once() {
        let c = from_roots(&[1.0, 1.0, -2.0]);
        let mut out = [0.0; MAX_DEGREE];
        let n = real_roots(&c, &mut out);
        assert_eq!(n, 2);
        assert!(
            (out[0] + 2.0).abs() < 1e-9 && (out[1] - 1.0).abs() < 1e-6,
            "{:?}",
            &out[..n]
        );
    }
}
