//! Solver settings and their builder.

use crate::WorkerError;
use serde::{Deserialize, Serialize};

/// Which solver takes the QP subproblems (see `sqp::qp`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QpBackend {
    /// The stage-structured interior point, clarabel where it declines or fails.
    Structured,
    /// clarabel for every QP.
    Clarabel,
}

/// How an indefinite Hessian block is made positive definite.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Convexification {
    /// Eigenvalues below the floor are raised to it.
    Project,
    /// Eigenvalues are replaced by their absolute values, then floored.
    Mirror,
}

/// Solver settings. [`Default`] gives the documented defaults; [`SqpSettings::builder`]
/// changes a few of them. A field missing from JSON reads as its default, so that the
/// evaluations stored before the field existed (they record these settings) still load.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SqpSettings {
    /// Iteration cap (QP solves).
    pub max_iterations: usize,
    /// Infinity norm of the equality residual c(z), in the constraints' own units. Default 1e-9.
    pub tol_feasibility: f64,
    /// Infinity norm of ∇f + Jᵀλ + ν, divided by max(1, ‖∇f‖∞). Default 1e-5: tighter
    /// buys bang-bang thrusts active-set zig-zag, not J or T.
    pub tol_stationarity: f64,
    /// Largest bound complementarity product ν_i·(distance to bound i). Default 1e-6.
    pub tol_complementarity: f64,
    pub convexification: Convexification,
    /// Floor of the eigenvalues of every Hessian block after convexification. Default 1e-7.
    pub min_curvature: f64,
    /// Armijo sufficient-decrease fraction of the merit line search. Default 1e-4.
    pub armijo: f64,
    /// Smallest step length tried before declaring a line-search failure. Default 1e-10.
    pub min_step: f64,
    /// Loosest and tightest QP tolerances; in between, qp_tol_factor × the current KKT
    /// residual. Defaults 1e-2 and 1e-10.
    pub qp_tol_loose: f64,
    pub qp_tol_tight: f64,
    /// Interior-point iteration cap of each QP.
    pub qp_max_iterations: u32,
    /// Smallest and largest weight ρ of the ρJᵀJ term that makes the exact Hessian
    /// positive definite when the reduced Hessian is. Defaults 1e-2 and 1e4.
    pub augmentation_initial: f64,
    pub augmentation_max: f64,
    /// First and largest curvature δ added on every variable (IPOPT's inertia correction)
    /// when ρJᵀJ alone does not make the Hessian positive definite. Defaults 1e-4 and 1e2.
    pub regularization_initial: f64,
    pub regularization_max: f64,
    /// Floor of the merit function's penalty ρ, relative to max(1, |f|). Default 1.
    pub merit_penalty_min: f64,
    /// Step limit of every variable bounded on both sides, as a fraction of its range: it keeps
    /// the first steps from a poor guess (a linearisation far from valid) from jumping
    /// across the box. Doubled after each full step that reached it (the line search, not
    /// the radius, handles steps that are too long), inactive once above 1. Default 0.05.
    pub trust_radius_initial: f64,
    /// Price of constraint violation in elastic mode, relative to max(1, ‖∇f‖∞); it bounds the
    /// elastic QP's multipliers, so it must not follow them up. Default 100.
    pub elastic_weight: f64,
    /// Factor by which δ grows while P is not yet positive definite. Default 2: the δ that
    /// works is overshot by at most 2×, so in TOC's end game, where some δ is needed every
    /// iteration, the steps are little damped (docs/TUNING.md).
    pub regularization_growth: f64,
    /// Factor by which δ falls from one iteration to the next. Default 3.
    pub regularization_decay: f64,
    /// When positive, an infeasible linearisation is answered by a QP without equality rows
    /// that charges `½ w ‖J d + c‖²`, w = this × max(1, ‖∇f‖∞) (a Gauss–Newton restoration
    /// step inside the trust region), instead of the elastic QP (0), whose doubled variables
    /// and large multipliers need a large δ. Default 100 (docs/TUNING.md).
    pub restoration_penalty: f64,
    /// Keep the multipliers across a restoration step instead of taking the QP's
    /// (w(Jd + c) in penalty mode). Default true.
    pub restoration_keeps_multipliers: bool,
    /// Penalty restoration steps that reduce ‖c‖∞ by less than 10% before the solve starts
    /// again with the elastic QP. Default 5.
    pub restoration_stalls: usize,
    /// clarabel's static regularisation of its KKT matrix. Default 1e-9 (clarabel: 1e-8, whose
    /// steps leave ‖c‖ above the 1e-9 feasibility tolerance).
    pub qp_static_regularization: f64,
    /// clarabel's fraction of the step to the cone boundary. Default 0.999 (clarabel: 0.99).
    pub qp_max_step_fraction: f64,
    /// QP tolerance as a fraction of the current KKT residual (within the loose and tight
    /// bounds): rough QPs far from the solution, exact ones near it. Default 0.1.
    pub qp_tol_factor: f64,
    /// Largest multiple of a full step tried (doubling while the merit keeps falling) once
    /// the trust region is inactive; 1: never longer than the QP's step. Default 16: in TOC's
    /// end game a thrust near a switch otherwise walks to its bound by short full steps,
    /// damped by the δ that P needs there.
    pub max_step_extension: f64,
    /// Curvature added on the diagonal of each variable that its bound holds (at the bound,
    /// with a multiplier pushing against it). The Lagrangian's curvature in a held variable
    /// does not change the QP's step while the bound holds, but where it is negative the
    /// inertia correction would add δ on every variable and damp the free ones; the held
    /// variables' own curvature makes that correction unnecessary. Default 1.
    pub active_bound_curvature: f64,
    /// Default [`QpBackend::Structured`]: fewer instructions and a lower time ratio to IPOPT
    /// than clarabel at the same convergence, on QOC and TOC alike (docs/TUNING.md).
    pub qp_backend: QpBackend,
}

impl Default for SqpSettings {
    fn default() -> Self {
        Self {
            max_iterations: 200,
            tol_feasibility: 1e-9,
            tol_stationarity: 1e-5,
            tol_complementarity: 1e-6,
            convexification: Convexification::Mirror,
            min_curvature: 1e-7,
            armijo: 1e-4,
            min_step: 1e-10,
            qp_tol_loose: 1e-2,
            qp_tol_tight: 1e-10,
            qp_max_iterations: 100,
            elastic_weight: 100.0,
            trust_radius_initial: 0.05,
            augmentation_initial: 1e-2,
            augmentation_max: 1e4,
            regularization_initial: 1e-4,
            regularization_max: 1e2,
            merit_penalty_min: 1.0,
            regularization_decay: 3.0,
            regularization_growth: 2.0,
            restoration_penalty: 100.0,
            restoration_keeps_multipliers: true,
            restoration_stalls: 5,
            qp_static_regularization: 1e-9,
            qp_max_step_fraction: 0.999,
            qp_tol_factor: 0.1,
            max_step_extension: 16.0,
            active_bound_curvature: 1.0,
            qp_backend: QpBackend::Structured,
        }
    }
}

impl SqpSettings {
    pub fn builder() -> SqpSettingsBuilder {
        SqpSettingsBuilder(Self::default())
    }
}

/// Builder over [`SqpSettings::default`].
#[derive(Debug, Clone, Copy)]
pub struct SqpSettingsBuilder(SqpSettings);

/// One chainable setter per named field of [`SqpSettings`].
macro_rules! setters {
    ($($field:ident: $ty:ty),* $(,)?) => {
        $(
            pub fn $field(mut self, v: $ty) -> Self {
                self.0.$field = v;
                self
            }
        )*
    };
}

impl SqpSettingsBuilder {
    setters!(
        max_iterations: usize,
        tol_feasibility: f64,
        tol_stationarity: f64,
        tol_complementarity: f64,
        convexification: Convexification,
        trust_radius_initial: f64,
        min_curvature: f64,
        regularization_decay: f64,
        restoration_penalty: f64,
        restoration_keeps_multipliers: bool,
        restoration_stalls: usize,
        qp_static_regularization: f64,
        qp_max_step_fraction: f64,
        qp_tol_factor: f64,
        regularization_max: f64,
        regularization_growth: f64,
        augmentation_max: f64,
        qp_tol_loose: f64,
        qp_tol_tight: f64,
        max_step_extension: f64,
        active_bound_curvature: f64,
        qp_backend: QpBackend,
    );

    /// The settings, or the first field whose value makes no sense.
    pub fn build(self) -> Result<SqpSettings, WorkerError> {
        let s = self.0;
        let positive = [
            ("tol_feasibility", s.tol_feasibility),
            ("tol_stationarity", s.tol_stationarity),
            ("tol_complementarity", s.tol_complementarity),
            ("min_curvature", s.min_curvature),
            ("min_step", s.min_step),
            ("qp_tol_loose", s.qp_tol_loose),
            ("qp_tol_tight", s.qp_tol_tight),
            ("qp_tol_factor", s.qp_tol_factor),
            ("augmentation_initial", s.augmentation_initial),
            ("regularization_initial", s.regularization_initial),
            ("trust_radius_initial", s.trust_radius_initial),
            ("elastic_weight", s.elastic_weight),
            ("qp_static_regularization", s.qp_static_regularization),
        ];
        for (field, v) in positive {
            if !(v > 0.0 && v.is_finite()) {
                return Err(invalid(
                    field,
                    format!("must be positive and finite, got {v}"),
                ));
            }
        }
        let at_least_one = [
            ("regularization_growth", s.regularization_growth),
            ("regularization_decay", s.regularization_decay),
            ("max_step_extension", s.max_step_extension),
        ];
        for (field, v) in at_least_one {
            if !(v >= 1.0 && v.is_finite()) {
                return Err(invalid(field, format!("must be at least 1, got {v}")));
            }
        }
        let ordered = [
            (
                "qp_tol_tight",
                s.qp_tol_tight,
                "qp_tol_loose",
                s.qp_tol_loose,
            ),
            (
                "augmentation_initial",
                s.augmentation_initial,
                "augmentation_max",
                s.augmentation_max,
            ),
            (
                "regularization_initial",
                s.regularization_initial,
                "regularization_max",
                s.regularization_max,
            ),
        ];
        for (low, a, high, b) in ordered {
            if a > b || b.is_nan() {
                return Err(invalid(
                    high,
                    format!("must be at least {low} ({a}), got {b}"),
                ));
            }
        }
        if !(s.armijo > 0.0 && s.armijo < 0.5) {
            return Err(invalid(
                "armijo",
                format!("must lie in (0, 0.5), got {}", s.armijo),
            ));
        }
        if !(s.qp_max_step_fraction > 0.0 && s.qp_max_step_fraction < 1.0) {
            return Err(invalid(
                "qp_max_step_fraction",
                format!("must lie in (0, 1), got {}", s.qp_max_step_fraction),
            ));
        }
        if !(s.restoration_penalty >= 0.0 && s.restoration_penalty.is_finite()) {
            return Err(invalid(
                "restoration_penalty",
                format!(
                    "must be 0 (elastic restoration) or positive, got {}",
                    s.restoration_penalty
                ),
            ));
        }
        for (field, v) in [
            ("merit_penalty_min", s.merit_penalty_min),
            ("active_bound_curvature", s.active_bound_curvature),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(invalid(field, format!("must be non-negative, got {v}")));
            }
        }
        for (field, v) in [
            ("max_iterations", s.max_iterations),
            ("qp_max_iterations", s.qp_max_iterations as usize),
            ("restoration_stalls", s.restoration_stalls),
        ] {
            if v == 0 {
                return Err(invalid(field, "must be at least 1"));
            }
        }
        Ok(s)
    }
}

fn invalid(field: &str, reason: impl Into<String>) -> WorkerError {
    WorkerError::invalid(format!("sqp.{field}"), reason)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_are_valid_and_the_builder_names_a_bad_field() {
        assert_eq!(
            SqpSettings::builder().build().unwrap(),
            SqpSettings::default()
        );
        let err = SqpSettings::builder()
            .qp_tol_tight(1.0)
            .build()
            .unwrap_err();
        assert!(err.to_string().contains("sqp.qp_tol_loose"), "{err}");
        let err = SqpSettings::builder()
            .tol_feasibility(f64::NAN)
            .build()
            .unwrap_err();
        assert!(err.to_string().contains("sqp.tol_feasibility"), "{err}");
        let err = SqpSettings::builder()
            .regularization_growth(0.5)
            .build()
            .unwrap_err();
        assert!(
            err.to_string().contains("sqp.regularization_growth"),
            "{err}"
        );
        let err = SqpSettings::builder()
            .max_iterations(0)
            .build()
            .unwrap_err();
        assert!(err.to_string().contains("sqp.max_iterations"), "{err}");
    }
}
