//! The box of initial states (the paper's Table 3) and reproducible uniform sampling from it.

use crate::dynamics::{NX, State};
use crate::error::WorkerError;
use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};
use serde::{Deserialize, Serialize};

/// Names of the state variables, in [`State`] order, for messages and file headers.
pub const STATE_NAMES: [&str; NX] = ["x", "vx", "z", "vz", "theta"];

/// Closed box `lower ≤ x ≤ upper`, per state variable (m, m/s, m, m/s, rad).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StateSpace {
    pub lower: State,
    pub upper: State,
}

impl Default for StateSpace {
    fn default() -> Self {
        Self::paper()
    }
}

impl StateSpace {
    /// Table 3: x, z ∈ [−10, 10] m; vx, vz ∈ [−5, 5] m/s; θ ∈ [−π/4, π/4] rad.
    pub fn paper() -> Self {
        let q = std::f64::consts::FRAC_PI_4;
        Self {
            lower: [-10.0, -5.0, -10.0, -5.0, -q],
            upper: [10.0, 5.0, 10.0, 5.0, q],
        }
    }

    /// A box is valid when every bound is finite and `lower ≤ upper`; the error names the variable.
    pub fn new(lower: State, upper: State) -> Result<Self, WorkerError> {
        for i in 0..NX {
            if !lower[i].is_finite() || !upper[i].is_finite() {
                return Err(WorkerError::invalid(
                    format!("bounds.{}", STATE_NAMES[i]),
                    "bounds must be finite numbers",
                ));
            }
            if lower[i] > upper[i] {
                return Err(WorkerError::invalid(
                    format!("bounds.{}", STATE_NAMES[i]),
                    format!("lower {} is above upper {}", lower[i], upper[i]),
                ));
            }
        }
        Ok(Self { lower, upper })
    }

    pub fn contains(&self, x: &State) -> bool {
        (0..NX).all(|i| self.lower[i] <= x[i] && x[i] <= self.upper[i])
    }

    /// Endless stream of uniform samples. ChaCha8 seeded through `seed_from_u64` and a
    /// 53-bit mantissa per coordinate are fully specified algorithms, so the same seed gives
    /// bit-identical states on every platform and every build.
    pub fn sampler(&self, seed: u64) -> impl Iterator<Item = State> + use<> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (lower, upper) = (self.lower, self.upper);
        std::iter::repeat_with(move || {
            let mut x = [0.0; NX];
            for i in 0..NX {
                x[i] = lower[i] + (upper[i] - lower[i]) * unit_uniform(&mut rng);
            }
            x
        })
    }

    /// The first `count` states of [`Self::sampler`].
    pub fn sample(&self, seed: u64, count: usize) -> Vec<State> {
        self.sampler(seed).take(count).collect()
    }
}

/// A uniform draw from [0, 1) with a 53-bit mantissa: the one mapping from the generator's
/// words to numbers, shared by every sampler so that each is as reproducible as this one.
pub(crate) fn unit_uniform(rng: &mut impl RngCore) -> f64 {
    (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_are_reproducible_and_inside_the_box() {
        let space = StateSpace::paper();
        let a = space.sample(7, 1000);
        let b = space.sample(7, 1000);
        assert_eq!(a, b);
        assert_ne!(a, space.sample(8, 1000));
        assert!(a.iter().all(|x| space.contains(x)));
        // Every coordinate spreads over its interval: the sample mean of a uniform on
        // [l, u] with n = 1000 lies within 4 standard errors of the midpoint.
        for i in 0..NX {
            let mean = a.iter().map(|x| x[i]).sum::<f64>() / a.len() as f64;
            let mid = 0.5 * (space.lower[i] + space.upper[i]);
            let se = (space.upper[i] - space.lower[i]) / (12.0f64 * 1000.0).sqrt();
            assert!(
                (mean - mid).abs() < 4.0 * se,
                "{} mean {mean}",
                STATE_NAMES[i]
            );
        }
    }

    #[test]
    fn a_prefix_of_a_larger_sample_is_the_smaller_sample() {
        let space = StateSpace::paper();
        assert_eq!(space.sample(3, 10), space.sample(3, 100)[..10]);
    }

    /// Pins the generator: a change of RNG or mapping would silently change every dataset.
    #[test]
    fn first_sample_of_seed_zero_is_pinned() {
        let x = StateSpace::paper().sample(0, 1)[0];
        let again = StateSpace::paper().sampler(0).next().unwrap();
        assert_eq!(x, again);
        assert_eq!(format!("{:.12?}", x), PINNED_SEED0);
    }

    const PINNED_SEED0: &str =
        "[4.181508308531, -0.340782777104, 3.982864853495, -4.398288343658, 0.595505723218]";

    #[test]
    fn invalid_bounds_name_the_variable() {
        let mut lower = StateSpace::paper().lower;
        let upper = StateSpace::paper().upper;
        lower[2] = 11.0;
        let err = StateSpace::new(lower, upper).unwrap_err().to_string();
        assert!(err.contains("bounds.z"), "{err}");
        lower[2] = f64::NAN;
        assert!(StateSpace::new(lower, upper).is_err());
    }
}
