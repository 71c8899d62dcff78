//! Non-linear refinement of a relative pose on the Sampson error in pixels: Levenberg-Marquardt
//! over a 5-DoF parametrisation (R ← R·exp([ω]x), unit t moved in its tangent plane), with a
//! robust loss applied by iteratively reweighted least squares. This is PoseLib's
//! `refine_relpose` in pixel units; RANSAC's local optimisation and the final polish both use it.

use nalgebra::{Matrix3, Rotation3, SMatrix, SVector, Vector3};

use super::{Correspondences, RelativePose};

/// The robust loss ρ(r²) of the refinement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RobustLoss {
    /// ρ = min(r², τ²): correspondences beyond τ do not pull (LO inside RANSAC).
    Truncated { threshold_sq: f64 },
    /// ρ = c² ln(1 + r²/c²) (the final polish, as PoseLib's default bundle loss).
    Cauchy { scale_sq: f64 },
}

impl RobustLoss {
    #[inline]
    fn cost(&self, r2: f64) -> f64 {
        match *self {
            RobustLoss::Truncated { threshold_sq } => r2.min(threshold_sq),
            RobustLoss::Cauchy { scale_sq } => scale_sq * (r2 / scale_sq).ln_1p(),
        }
    }

    /// dρ/d(r²), the IRLS weight.
    #[inline]
    fn weight(&self, r2: f64) -> f64 {
        match *self {
            RobustLoss::Truncated { threshold_sq } => {
                if r2 < threshold_sq {
                    1.0
                } else {
                    0.0
                }
            }
            RobustLoss::Cauchy { scale_sq } => 1.0 / (1.0 + r2 / scale_sq),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineOptions {
    pub loss: RobustLoss,
    pub max_iterations: usize,
}

/// Stop when the largest gradient entry falls below this (px² per unit parameter).
const GRADIENT_TOLERANCE: f64 = 1e-10;
/// Stop when the parameter step is below this (radians / unit-sphere units).
const STEP_TOLERANCE: f64 = 1e-9;
const INITIAL_LAMBDA: f64 = 1e-4;
const MAX_LAMBDA: f64 = 1e10;

/// Refines `pose` (unit translation) on the correspondences `indices` of `data`. Returns the number
/// of accepted steps. A pose that cannot be improved, or too few indices, leaves `pose` unchanged.
pub fn refine_relative_pose(
    data: &Correspondences,
    indices: &[usize],
    pose: &mut RelativePose,
    options: &RefineOptions,
) -> usize {
    if indices.len() < 5 || pose.translation.norm() == 0.0 {
        return 0;
    }
    let mut lambda = INITIAL_LAMBDA;
    let mut cost = total_cost(data, indices, pose, &options.loss);
    if !cost.is_finite() {
        return 0;
    }
    let mut accepted = 0;
    for _ in 0..options.max_iterations {
        let (jtj, jtr) = normal_equations(data, indices, pose, &options.loss);
        if jtr.amax() < GRADIENT_TOLERANCE {
            break;
        }
        let mut improved = false;
        while lambda < MAX_LAMBDA {
            let mut damped = jtj;
            for k in 0..5 {
                damped[(k, k)] += lambda * (1.0 + jtj[(k, k)]);
            }
            let Some(chol) = damped.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = -chol.solve(&jtr);
            let candidate = apply_step(pose, &step);
            let new_cost = total_cost(data, indices, &candidate, &options.loss);
            if new_cost < cost {
                *pose = candidate;
                cost = new_cost;
                lambda = (lambda * 0.1).max(1e-12);
                accepted += 1;
                improved = step.amax() >= STEP_TOLERANCE;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    accepted
}

fn total_cost(
    data: &Correspondences,
    indices: &[usize],
    pose: &RelativePose,
    loss: &RobustLoss,
) -> f64 {
    let f = data.fundamental(&pose.essential());
    indices
        .iter()
        .map(|&i| loss.cost(data.sampson_distance_sq_at(&f, i)))
        .sum()
}

/// Orthonormal basis of the tangent plane of the unit sphere at `t`.
fn tangent_basis(t: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let axis = if t.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let b1 = t.cross(&axis).normalize();
    let b2 = t.cross(&b1);
    (b1, b2)
}

fn apply_step(pose: &RelativePose, step: &SVector<f64, 5>) -> RelativePose {
    let (b1, b2) = tangent_basis(&pose.translation);
    let rotation = pose.rotation * Rotation3::new(Vector3::new(step[0], step[1], step[2]));
    let t = pose.translation + b1 * step[3] + b2 * step[4];
    RelativePose::new(rotation, t.normalize())
}

/// Weighted JᵀJ and Jᵀr of the signed Sampson residuals `r = C/√D` in pixels.
fn normal_equations(
    data: &Correspondences,
    indices: &[usize],
    pose: &RelativePose,
    loss: &RobustLoss,
) -> (SMatrix<f64, 5, 5>, SVector<f64, 5>) {
    let r = pose.rotation.matrix();
    let t = pose.translation;
    let (b1, b2) = tangent_basis(&t);
    let tx = t.cross_matrix();
    let de: [Matrix3<f64>; 5] = [
        tx * r * Vector3::x().cross_matrix(),
        tx * r * Vector3::y().cross_matrix(),
        tx * r * Vector3::z().cross_matrix(),
        b1.cross_matrix() * r,
        b2.cross_matrix() * r,
    ];
    let f = data.fundamental(&(tx * r));
    let df: [Matrix3<f64>; 5] = std::array::from_fn(|k| data.fundamental(&de[k]));
    let mut jtj = SMatrix::<f64, 5, 5>::zeros();
    let mut jtr = SVector::<f64, 5>::zeros();
    for &i in indices {
        let (ua, va, ub, vb) = data.pixel(i);
        let fa0 = f[(0, 0)] * ua + f[(0, 1)] * va + f[(0, 2)];
        let fa1 = f[(1, 0)] * ua + f[(1, 1)] * va + f[(1, 2)];
        let fa2 = f[(2, 0)] * ua + f[(2, 1)] * va + f[(2, 2)];
        let fb0 = f[(0, 0)] * ub + f[(1, 0)] * vb + f[(2, 0)];
        let fb1 = f[(0, 1)] * ub + f[(1, 1)] * vb + f[(2, 1)];
        let c = ub * fa0 + vb * fa1 + fa2;
        let d = fa0 * fa0 + fa1 * fa1 + fb0 * fb0 + fb1 * fb1;
        // Also skips NaN.
        if d.is_nan() || d <= 0.0 {
            continue;
        }
        let s = 1.0 / d.sqrt();
        let res = c * s;
        let w = loss.weight(res * res);
        if w == 0.0 {
            continue;
        }
        let mut j = SVector::<f64, 5>::zeros();
        for (k, g) in df.iter().enumerate() {
            let ga0 = g[(0, 0)] * ua + g[(0, 1)] * va + g[(0, 2)];
            let ga1 = g[(1, 0)] * ua + g[(1, 1)] * va + g[(1, 2)];
            let ga2 = g[(2, 0)] * ua + g[(2, 1)] * va + g[(2, 2)];
            let gb0 = g[(0, 0)] * ub + g[(1, 0)] * vb + g[(2, 0)];
            let gb1 = g[(0, 1)] * ub + g[(1, 1)] * vb + g[(2, 1)];
            let dc = ub * ga0 + vb * ga1 + ga2;
            let dd = 2.0 * (fa0 * ga0 + fa1 * ga1 + fb0 * gb0 + fb1 * gb1);
            j[k] = s * (dc - 0.5 * res * s * dd);
        }
        // Symmetric rank-1 update of the upper triangle; mirrored below.
        for a in 0..5 {
            let wja = w * j[a];
            for b in a..5 {
                jtj[(a, b)] += wja * j[b];
            }
            jtr[a] += wja * res;
        }
    }
    for a in 0..5 {
        for b in 0..a {
            jtj[(a, b)] = jtj[(b, a)];
        }
    }
    (jtj, jtr)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::synthetic::{street_scene, SceneOptions};

    #[test]
    fn jacobian_matches_finite_differences() {
        let p = street_scene(
            3,
            &SceneOptions {
                num_points: 50,
                outlier_ratio: 0.0,
                ..Default::default()
            },
        );
        let data = Correspondences::new(&p.points_a, &p.points_b, &p.k, &p.k).expect("valid");
        let pose = apply_step(
            &p.pose_b_a.with_unit_translation(),
            &SVector::from([0.01, -0.02, 0.005, 0.03, -0.01]),
        );
        let loss = RobustLoss::Cauchy { scale_sq: 1e12 }; // ~quadratic, weight ≈ 1
        let idx: Vec<usize> = (0..data.len()).collect();
        let (_, jtr) = normal_equations(&data, &idx, &pose, &loss);
        // ½ Σ r² has gradient Jᵀr; compare with central differences of the cost (quadratic loss).
        let h = 1e-6;
        for k in 0..5 {
            let mut e = SVector::<f64, 5>::zeros();
            e[k] = h;
            let plus = total_cost(&data, &idx, &apply_step(&pose, &e), &loss);
            let minus = total_cost(&data, &idx, &apply_step(&pose, &(-e)), &loss);
            let numeric = 0.25 * (plus - minus) / h;
            // Finite differences of a cost ~1e5 px²: relative agreement to 1e-4 checks the algebra.
            assert!(
                (numeric - jtr[k]).abs() <= 1e-4 * jtr[k].abs().max(1.0),
                "k={k}: {numeric} vs {}",
                jtr[k]
            );
        }
    }

    #[test]
    fn refinement_recovers_a_perturbed_pose() {
        let p = street_scene(
            4,
            &SceneOptions {
                num_points: 300,
                outlier_ratio: 0.0,
                ..Default::default()
            },
        );
        let data = Correspondences::new(&p.points_a, &p.points_b, &p.k, &p.k).expect("valid");
        let gt = p.pose_b_a.with_unit_translation();
        let mut pose = apply_step(&gt, &SVector::from([0.01, -0.01, 0.005, 0.05, -0.03]));
        let idx: Vec<usize> = (0..data.len()).collect();
        let opts = RefineOptions {
            loss: RobustLoss::Cauchy { scale_sq: 1.0 },
            max_iterations: 100,
        };
        refine_relative_pose(&data, &idx, &mut pose, &opts);
        // 300 points with 0.5 px noise: the estimate's spread is well below 0.5°.
        let err = pose.error_against(&gt).max_deg();
        assert!(err < 0.5, "error after refinement {err}°");
    }
}
