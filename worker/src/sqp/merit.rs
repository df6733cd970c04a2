//! The augmented-Lagrangian merit function and its line search.

use super::Nlp;

/// Objective and merit `f + λ(α)ᵀc + ρ/2 ‖c‖²` at `z + α d` clamped into the bounds, with the
/// multipliers stepped by min(α, 1) towards the QP's; the point and its constraints are left
/// in `trial`.
#[allow(clippy::too_many_arguments)]
pub(super) fn merit_along(
    nlp: &dyn Nlp,
    z: &[f64],
    d: &[f64],
    alpha: f64,
    (lower, upper): (&[f64], &[f64]),
    (lambda, qp_lambda): (&[f64], &[f64]),
    rho: f64,
    (trial_z, trial_c): (&mut [f64], &mut [f64]),
) -> (f64, f64) {
    for i in 0..z.len() {
        trial_z[i] = (z[i] + alpha * d[i]).clamp(lower[i], upper[i]);
    }
    let f = nlp.objective(trial_z);
    nlp.constraints(trial_z, trial_c);
    let multiplier_step = alpha.min(1.0);
    let lambda_dot_c: f64 = trial_c
        .iter()
        .zip(lambda.iter().zip(qp_lambda))
        .map(|(c, (l, lq))| (l + multiplier_step * (lq - l)) * c)
        .sum();
    let c_sq: f64 = trial_c.iter().map(|v| v * v).sum();
    (f, f + lambda_dot_c + 0.5 * rho * c_sq)
}
