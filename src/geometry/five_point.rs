//! The five-point relative-pose solver: every essential matrix consistent with five bearing
//! correspondences.
//!
//! D. Nistér, "An efficient solution to the five-point relative pose problem", IEEE TPAMI 26(6),
//! 2004 — the formulation PoseLib's `relpose_5pt` follows: the 4-D null space of the epipolar
//! constraints gives `E = xX + yY + zZ + W`; `det E = 0` and `2EEᵀE − tr(EEᵀ)E = 0` are ten cubics
//! in 20 monomials; Gauss-Jordan elimination of the first ten columns leaves three equations whose
//! 3×3 polynomial matrix in z has a degree-10 determinant, solved by Sturm bisection. Each real
//! root gives (x, y) from the null vector of that matrix.
//!
//! Everything lives on the stack; a call costs a few microseconds.

use nalgebra::{Matrix3, SMatrix, Vector3};

use super::sturm;

/// Unit vector of the Householder reflection that mixes the null-space basis: (1, 2, 3, 4)/√30.
const MIX_HOUSEHOLDER: [f64; 4] = [
    0.18257418583505536,
    0.3651483716701107,
    0.5477225575051661,
    0.7302967433402214,
];

/// At most ten real solutions (the degree of the determinant polynomial).
pub const MAX_SOLUTIONS: usize = 10;
/// Pivots below this magnitude mean the five constraints are (numerically) dependent.
const MIN_PIVOT: f64 = 1e-12;
/// Null vectors of the 3×3 z-matrix with a relative third component below this are at infinity.
const MIN_NULL_VECTOR_Z_REL: f64 = 1e-12;

/// Up to ten essential matrices, each scaled to unit Frobenius norm.
#[derive(Debug, Clone, Copy)]
pub struct EssentialSolutions {
    matrices: [Matrix3<f64>; MAX_SOLUTIONS],
    len: usize,
}

impl EssentialSolutions {
    fn empty() -> Self {
        Self {
            matrices: [Matrix3::zeros(); MAX_SOLUTIONS],
            len: 0,
        }
    }

    pub fn as_slice(&self) -> &[Matrix3<f64>] {
        &self.matrices[..self.len]
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// Every real essential matrix `E` with `b_iᵀ E a_i = 0` for the five correspondences (bearings in
/// camera a and camera b, any scale). Only the first five entries are used; fewer than five or a
/// degenerate configuration gives no solution.
pub fn essential_five_point(
    bearings_a: &[Vector3<f64>],
    bearings_b: &[Vector3<f64>],
) -> EssentialSolutions {
    let mut out = EssentialSolutions::empty();
    if bearings_a.len() < 5 || bearings_b.len() < 5 {
        return out;
    }
    let Some(basis) = null_space(bearings_a, bearings_b) else {
        return out;
    };
    // Entry (r, c) of E as a linear polynomial [x, y, z, 1] in the null-space coordinates.
    let mut e = [[[0.0; 4]; 3]; 3];
    for (r, row) in e.iter_mut().enumerate() {
        for (c, entry) in row.iter_mut().enumerate() {
            for (k, v) in basis.iter().enumerate() {
                entry[k] = v[3 * r + c];
            }
        }
    }
    let m = constraint_matrix(&e);
    let left = m.fixed_view::<10, 10>(0, 0).into_owned();
    let right = m.fixed_view::<10, 10>(0, 10).into_owned();
    let Some(b) = left.lu().solve(&right) else {
        return out;
    };
    if b.iter().any(|v| !v.is_finite()) {
        return out;
    }
    let z_matrix = z_polynomial_matrix(&b);
    let det = determinant_polynomial(&z_matrix);
    let mut roots = [0.0; sturm::MAX_DEGREE];
    let num_roots = sturm::real_roots(&det, &mut roots);
    for &z in &roots[..num_roots] {
        let mut rows = [Vector3::zeros(); 3];
        for (i, row) in rows.iter_mut().enumerate() {
            for j in 0..3 {
                row[j] = eval(&z_matrix[i][j], z);
            }
        }
        let crosses = [
            rows[0].cross(&rows[1]),
            rows[0].cross(&rows[2]),
            rows[1].cross(&rows[2]),
        ];
        let Some(v) = crosses
            .iter()
            .max_by(|a, b| a.norm_squared().total_cmp(&b.norm_squared()))
        else {
            continue;
        };
        if !(v.z.abs() > MIN_NULL_VECTOR_Z_REL * v.norm()) {
            continue;
        }
        let (x, y, z) = polish(&m, v.x / v.z, v.y / v.z, z);
        let mut em = Matrix3::zeros();
        for r in 0..3 {
            for c in 0..3 {
                let l = &e[r][c];
                em[(r, c)] = x * l[0] + y * l[1] + z * l[2] + l[3];
            }
        }
        let norm = em.norm();
        if norm.is_finite() && norm > 0.0 && out.len < MAX_SOLUTIONS {
            out.matrices[out.len] = em / norm;
            out.len += 1;
        }
    }
    out
}

/// Gauss-Newton on the ten original cubic constraints `M · monomials(x, y, z) = 0`. The root of
/// the determinant and the elimination lose digits for clustered roots or a poorly conditioned
/// 10×10 block; the original system does not share that conditioning, so a few steps restore
/// full precision (quadratic convergence from the close start). Keeps the start if a step fails.
fn polish(m: &SMatrix<f64, 10, 20>, x0: f64, y0: f64, z0: f64) -> (f64, f64, f64) {
    let (mut x, mut y, mut z) = (x0, y0, z0);
    for _ in 0..POLISH_STEPS {
        let mon = monomials(x, y, z);
        let f = m * mon;
        let (dx, dy, dz) = monomial_gradients(x, y, z);
        let j = nalgebra::SMatrix::<f64, 10, 3>::from_columns(&[m * dx, m * dy, m * dz]);
        let jtj = j.transpose() * j;
        let jtf = j.transpose() * f;
        let Some(step) = jtj.lu().solve(&(-jtf)) else {
            break;
        };
        if !step.iter().all(|v| v.is_finite()) {
            break;
        }
        x += step[0];
        y += step[1];
        z += step[2];
        if step.norm() <= POLISH_TOLERANCE * (1.0 + x.abs() + y.abs() + z.abs()) {
            break;
        }
    }
    (x, y, z)
}

/// Gauss-Newton steps of the solution polish (two suffice from a root the Sturm step found).
const POLISH_STEPS: usize = 3;
const POLISH_TOLERANCE: f64 = 1e-13;

fn monomials(x: f64, y: f64, z: f64) -> nalgebra::SVector<f64, 20> {
    nalgebra::SVector::<f64, 20>::from([
        x * x * x,
        y * y * y,
        x * x * y,
        x * y * y,
        x * x * z,
        x * x,
        y * y * z,
        y * y,
        x * y * z,
        x * y,
        x * z * z,
        x * z,
        x,
        y * z * z,
        y * z,
        y,
        z * z * z,
        z * z,
        z,
        1.0,
    ])
}

type Mon = nalgebra::SVector<f64, 20>;

/// Partial derivatives of [`monomials`] with respect to x, y and z.
fn monomial_gradients(x: f64, y: f64, z: f64) -> (Mon, Mon, Mon) {
    let dx = Mon::from([
        3.0 * x * x,
        0.0,
        2.0 * x * y,
        y * y,
        2.0 * x * z,
        2.0 * x,
        0.0,
        0.0,
        y * z,
        y,
        z * z,
        z,
        1.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
    ]);
    let dy = Mon::from([
        0.0,
        3.0 * y * y,
        x * x,
        2.0 * x * y,
        0.0,
        0.0,
        2.0 * y * z,
        2.0 * y,
        x * z,
        x,
        0.0,
        0.0,
        0.0,
        z * z,
        z,
        1.0,
        0.0,
        0.0,
        0.0,
        0.0,
    ]);
    let dz = Mon::from([
        0.0,
        0.0,
        0.0,
        0.0,
        x * x,
        0.0,
        y * y,
        0.0,
        x * y,
        0.0,
        2.0 * x * z,
        x,
        0.0,
        2.0 * y * z,
        y,
        0.0,
        3.0 * z * z,
        2.0 * z,
        1.0,
        0.0,
    ]);
    (dx, dy, dz)
}

/// Four 9-vectors (row-major E) spanning the null space of the 5×9 epipolar constraint matrix,
/// by Gauss-Jordan elimination with full pivoting.
fn null_space(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> Option<[[f64; 9]; 4]> {
    let mut m = [[0.0f64; 9]; 5];
    for i in 0..5 {
        for r in 0..3 {
            for c in 0..3 {
                m[i][3 * r + c] = b[i][r] * a[i][c];
            }
        }
    }
    let mut perm = [0usize, 1, 2, 3, 4, 5, 6, 7, 8];
    for k in 0..5 {
        let (mut pi, mut pj, mut best) = (k, k, 0.0f64);
        for (i, row) in m.iter().enumerate().skip(k) {
            for (j, v) in row.iter().enumerate().skip(k) {
                if v.abs() > best {
                    (pi, pj, best) = (i, j, v.abs());
                }
            }
        }
        if !(best > MIN_PIVOT) {
            return None;
        }
        m.swap(k, pi);
        if pj != k {
            for row in m.iter_mut() {
                row.swap(k, pj);
            }
            perm.swap(k, pj);
        }
        let pivot = m[k][k];
        for v in m[k].iter_mut() {
            *v /= pivot;
        }
        let pivot_row = m[k];
        for (i, row) in m.iter_mut().enumerate() {
            if i != k {
                let f = row[k];
                if f != 0.0 {
                    for (v, p) in row.iter_mut().zip(pivot_row.iter()) {
                        *v -= f * p;
                    }
                }
            }
        }
    }
    let mut basis = [[0.0; 9]; 4];
    for (f, v) in basis.iter_mut().enumerate() {
        v[perm[5 + f]] = 1.0;
        for r in 0..5 {
            v[perm[r]] = -m[r][5 + f];
        }
    }
    // Orthonormalise (modified Gram-Schmidt). The raw basis has W = e_free, so a true E with a
    // small entry at that free index would need huge (x, y, z) and lose precision; an orthonormal
    // basis makes that coincidence as unlikely as for PoseLib's QR-based basis.
    for i in 0..4 {
        for j in 0..i {
            let d: f64 = (0..9).map(|k| basis[i][k] * basis[j][k]).sum();
            for k in 0..9 {
                basis[i][k] -= d * basis[j][k];
            }
        }
        let n = basis[i].iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(n > MIN_PIVOT) {
            return None;
        }
        basis[i].iter_mut().for_each(|v| *v /= n);
    }
    // Mix the orthonormal basis by a fixed generic orthogonal 4×4 (a Householder reflection).
    // Street scenes have structured E (forward t makes E₂₂ ≈ 0), and the pivoting aligns the basis
    // with that structure: without the mix, E often has a tiny W-component, which makes (x, y, z)
    // huge and the 10×10 elimination singular (seen on ~5 % of street samples).
    let v = MIX_HOUSEHOLDER;
    let mut mixed = [[0.0; 9]; 4];
    for (j, out) in mixed.iter_mut().enumerate() {
        for (i, b) in basis.iter().enumerate() {
            let h = if i == j { 1.0 } else { 0.0 } - 2.0 * v[i] * v[j];
            for k in 0..9 {
                out[k] += h * b[k];
            }
        }
    }
    Some(mixed)
}

type Lin = [f64; 4]; // x, y, z, 1
type Quad = [f64; 10]; // xx, yy, zz, xy, xz, yz, x, y, z, 1
                       // Cubic monomials in Nistér's order: x³ y³ x²y xy² x²z x² y²z y² xyz xy | xz² xz x yz² yz y z³ z² z 1
type Cubic = [f64; 20];

fn mul_ll(a: &Lin, b: &Lin) -> Quad {
    [
        a[0] * b[0],
        a[1] * b[1],
        a[2] * b[2],
        a[0] * b[1] + a[1] * b[0],
        a[0] * b[2] + a[2] * b[0],
        a[1] * b[2] + a[2] * b[1],
        a[0] * b[3] + a[3] * b[0],
        a[1] * b[3] + a[3] * b[1],
        a[2] * b[3] + a[3] * b[2],
        a[3] * b[3],
    ]
}

fn mul_ql(q: &Quad, l: &Lin) -> Cubic {
    let [xx, yy, zz, xy, xz, yz, x, y, z, one] = *q;
    let [lx, ly, lz, l1] = *l;
    [
        xx * lx,
        yy * ly,
        xx * ly + xy * lx,
        yy * lx + xy * ly,
        xx * lz + xz * lx,
        xx * l1 + x * lx,
        yy * lz + yz * ly,
        yy * l1 + y * ly,
        xy * lz + xz * ly + yz * lx,
        xy * l1 + x * ly + y * lx,
        zz * lx + xz * lz,
        xz * l1 + x * lz + z * lx,
        x * l1 + one * lx,
        zz * ly + yz * lz,
        yz * l1 + y * lz + z * ly,
        y * l1 + one * ly,
        zz * lz,
        zz * l1 + z * lz,
        z * l1 + one * lz,
        one * l1,
    ]
}

fn sub_q(a: &Quad, b: &Quad) -> Quad {
    std::array::from_fn(|i| a[i] - b[i])
}

fn axpy_c(acc: &mut Cubic, s: f64, c: &Cubic) {
    for (a, v) in acc.iter_mut().zip(c.iter()) {
        *a += s * v;
    }
}

/// The 10×20 coefficient matrix of `det E = 0` and the nine entries of `2EEᵀE − tr(EEᵀ)E = 0`.
fn constraint_matrix(e: &[[Lin; 3]; 3]) -> SMatrix<f64, 10, 20> {
    let mut rows = [[0.0; 20]; 10];
    // det E by cofactors along the first row.
    let m0 = sub_q(&mul_ll(&e[1][1], &e[2][2]), &mul_ll(&e[1][2], &e[2][1]));
    let m1 = sub_q(&mul_ll(&e[1][0], &e[2][2]), &mul_ll(&e[1][2], &e[2][0]));
    let m2 = sub_q(&mul_ll(&e[1][0], &e[2][1]), &mul_ll(&e[1][1], &e[2][0]));
    axpy_c(&mut rows[0], 1.0, &mul_ql(&m0, &e[0][0]));
    axpy_c(&mut rows[0], -1.0, &mul_ql(&m1, &e[0][1]));
    axpy_c(&mut rows[0], 1.0, &mul_ql(&m2, &e[0][2]));
    // EEᵀ (symmetric), then A = 2EEᵀ − tr(EEᵀ) I and the cubics (A E)_ij.
    let mut eet = [[[0.0; 10]; 3]; 3];
    for i in 0..3 {
        for j in i..3 {
            let mut q = [0.0; 10];
            for k in 0..3 {
                let p = mul_ll(&e[i][k], &e[j][k]);
                for (a, v) in q.iter_mut().zip(p.iter()) {
                    *a += v;
                }
            }
            eet[i][j] = q;
            eet[j][i] = q;
        }
    }
    let trace: Quad = std::array::from_fn(|m| eet[0][0][m] + eet[1][1][m] + eet[2][2][m]);
    let mut a = [[[0.0; 10]; 3]; 3];
    for i in 0..3 {
        for k in 0..3 {
            a[i][k] =
                std::array::from_fn(|m| 2.0 * eet[i][k][m] - if i == k { trace[m] } else { 0.0 });
        }
    }
    for i in 0..3 {
        for j in 0..3 {
            let row = &mut rows[1 + 3 * i + j];
            for k in 0..3 {
                axpy_c(row, 1.0, &mul_ql(&a[i][k], &e[k][j]));
            }
        }
    }
    SMatrix::<f64, 10, 20>::from_fn(|r, c| rows[r][c])
}

/// Polynomial in z, ascending coefficients, degree ≤ 4.
type ZPoly = [f64; 5];

/// From the eliminated system `[I | B]`: rows `e − z f`, `g − z h`, `i − z j` (Nistér's ⟨k⟩, ⟨l⟩,
/// ⟨m⟩) as a 3×3 matrix of z-polynomials acting on `[x, y, 1]`.
fn z_polynomial_matrix(b: &SMatrix<f64, 10, 10>) -> [[ZPoly; 3]; 3] {
    let mut out = [[[0.0; 5]; 3]; 3];
    for (row, (e, f)) in [(4, 5), (6, 7), (8, 9)].into_iter().enumerate() {
        // Trailing columns: 0 xz², 1 xz, 2 x, 3 yz², 4 yz, 5 y, 6 z³, 7 z², 8 z, 9 1.
        out[row][0] = [
            b[(e, 2)],
            b[(e, 1)] - b[(f, 2)],
            b[(e, 0)] - b[(f, 1)],
            -b[(f, 0)],
            0.0,
        ];
        out[row][1] = [
            b[(e, 5)],
            b[(e, 4)] - b[(f, 5)],
            b[(e, 3)] - b[(f, 4)],
            -b[(f, 3)],
            0.0,
        ];
        out[row][2] = [
            b[(e, 9)],
            b[(e, 8)] - b[(f, 9)],
            b[(e, 7)] - b[(f, 8)],
            b[(e, 6)] - b[(f, 7)],
            -b[(f, 6)],
        ];
    }
    out
}

fn eval(p: &ZPoly, z: f64) -> f64 {
    (((p[4] * z + p[3]) * z + p[2]) * z + p[1]) * z + p[0]
}

/// Product of ascending-coefficient polynomials; `out.len() >= a.len() + b.len() - 1`.
fn poly_mul(a: &[f64], b: &[f64], out: &mut [f64]) {
    out.iter_mut().for_each(|v| *v = 0.0);
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            out[i + j] += x * y;
        }
    }
}

/// `det` of the 3×3 z-polynomial matrix, a degree-10 polynomial (11 ascending coefficients).
fn determinant_polynomial(p: &[[ZPoly; 3]; 3]) -> [f64; 11] {
    let mut det = [0.0; 11];
    let mut t1 = [0.0; 9];
    let mut t2 = [0.0; 9];
    let mut prod = [0.0; 14];
    // Cofactor expansion along the first row: Σ_j (−1)^j p[0][j] · minor_j.
    for (j, sign) in [(0usize, 1.0), (1, -1.0), (2, 1.0)] {
        let (c0, c1) = match j {
            0 => (1, 2),
            1 => (0, 2),
            _ => (0, 1),
        };
        poly_mul(&p[1][c0], &p[2][c1], &mut t1);
        poly_mul(&p[1][c1], &p[2][c0], &mut t2);
        let minor: [f64; 9] = std::array::from_fn(|i| t1[i] - t2[i]);
        poly_mul(&p[0][j], &minor, &mut prod);
        for (d, v) in det.iter_mut().zip(prod.iter()) {
            *d += sign * v;
        }
    }
    det
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::RelativePose;
    use nalgebra::Rotation3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    pub(super) fn random_problem(
        rng: &mut ChaCha8Rng,
    ) -> (RelativePose, Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
        let gt = RelativePose::new(
            Rotation3::from_euler_angles(
                rng.gen_range(-0.3..0.3),
                rng.gen_range(-0.3..0.3),
                rng.gen_range(-0.3..0.3),
            ),
            Vector3::new(
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
            ),
        )
        .with_unit_translation();
        let (mut a, mut b) = (Vec::new(), Vec::new());
        while a.len() < 5 {
            let x = Vector3::new(
                rng.gen_range(-3.0..3.0),
                rng.gen_range(-3.0..3.0),
                rng.gen_range(2.0..12.0),
            );
            let xb = gt.rotation * x + gt.translation;
            if xb.z > 0.5 {
                a.push(x.normalize());
                b.push(xb.normalize());
            }
        }
        (gt, a, b)
    }

    /// Distance between essential matrices up to scale and sign.
    pub(super) fn e_distance(e: &Matrix3<f64>, gt: &Matrix3<f64>) -> f64 {
        let (e, gt) = (e / e.norm(), gt / gt.norm());
        (e - gt).norm().min((e + gt).norm())
    }

    #[test]
    fn true_essential_is_among_the_solutions() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let trials = 500;
        let (mut exact, mut usable) = (0, 0);
        for _ in 0..trials {
            let (gt, a, b) = random_problem(&mut rng);
            let sols = essential_five_point(&a, &b);
            let best = sols
                .as_slice()
                .iter()
                .map(|e| e_distance(e, &gt.essential()))
                .fold(f64::MAX, f64::min);
            exact += usize::from(best < 1e-6);
            usable += usize::from(best < 1e-2);
        }
        // Noise-free data. The Gröbner elimination is ill-conditioned for a few configurations
        // (the 10×10 block's smallest singular value drops to ~1e-5), as Nistér's and PoseLib's
        // error histograms show: demand 1e-6 (≈1e-4° of pose error) for 95 % of the problems and
        // 1e-2 for 98 %; RANSAC only loses the odd sample to the tail.
        assert!(exact * 100 >= 95 * trials, "exact: {exact}/{trials}");
        assert!(usable * 100 >= 98 * trials, "usable: {usable}/{trials}");
    }

    #[test]
    fn every_solution_satisfies_the_epipolar_constraints() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        for _ in 0..200 {
            let (_, a, b) = random_problem(&mut rng);
            for e in essential_five_point(&a, &b).as_slice() {
                // E lies in the null space by construction: residuals are rounding only.
                for i in 0..5 {
                    assert!((b[i].transpose() * e * a[i])[0].abs() < 1e-9);
                }
                assert!((e.norm() - 1.0).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn degenerate_samples_give_no_solution_without_panicking() {
        let p = Vector3::new(0.1, 0.2, 1.0).normalize();
        let same = vec![p; 5];
        assert!(essential_five_point(&same, &same).is_empty());
        let nan = vec![Vector3::new(f64::NAN, 0.0, 1.0); 5];
        assert!(essential_five_point(&nan, &nan).is_empty());
        assert!(essential_five_point(&same[..4], &same[..4]).is_empty());
    }
}
