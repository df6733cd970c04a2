//! Learning-rate range test (Smith 2017, as in the paper): train with the rate rising
//! exponentially every minibatch from 1e-6, smooth the loss, take the rate where the smoothed
//! loss falls fastest, and round it up to a power of ten.

use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainerError};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LrFinderSettings {
    pub start_lr: f64,
    pub end_lr: f64,
    /// At least this many minibatches even when one epoch is shorter, so small datasets still
    /// sweep the range finely enough.
    pub min_steps: usize,
    /// Weight of the past in the exponential moving average of the loss that watches for
    /// divergence.
    pub smoothing: f64,
    /// The sweep stops once that average exceeds this multiple of its minimum.
    pub divergence: f64,
}

impl Default for LrFinderSettings {
    fn default() -> Self {
        Self {
            start_lr: 1e-6,
            end_lr: 1.0,
            min_steps: 100,
            smoothing: 0.98,
            divergence: 4.0,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LrPoint {
    pub lr: f64,
    pub loss: f64,
    /// Centred moving average of `loss`.
    pub smoothed: f64,
}

/// The stored curve and what was read off it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LrFinding {
    pub curve: Vec<LrPoint>,
    /// Rate at the minimum of the moving-averaged change in smoothed loss per minibatch.
    pub steepest_lr: f64,
    /// `steepest_lr` rounded up to a power of ten: the initial rate of the full run.
    pub suggested_lr: f64,
}

/// Accumulates the range test minibatch by minibatch.
#[derive(Clone, Debug)]
pub struct LrSweep {
    settings: LrFinderSettings,
    steps: usize,
    average: f64,
    best: f64,
    /// (learning rate, minibatch loss)
    curve: Vec<(f64, f64)>,
}

impl LrSweep {
    pub fn new(settings: LrFinderSettings, steps: usize) -> Result<Self> {
        if !(settings.start_lr > 0.0 && settings.end_lr > settings.start_lr) {
            return Err(TrainerError::setting(
                "lr_finder",
                format!(
                    "needs 0 < start_lr < end_lr, got {} and {}",
                    settings.start_lr, settings.end_lr
                ),
            ));
        }
        if steps < 2 {
            return Err(TrainerError::setting(
                "lr_finder",
                "needs at least two minibatches",
            ));
        }
        Ok(Self {
            settings,
            steps,
            average: 0.0,
            best: f64::INFINITY,
            curve: Vec::with_capacity(steps),
        })
    }

    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Learning rate of minibatch `step` (0-based).
    pub fn lr(&self, step: usize) -> f64 {
        let s = &self.settings;
        s.start_lr * (s.end_lr / s.start_lr).powf(step as f64 / (self.steps - 1) as f64)
    }

    /// Records the loss of the next minibatch; false once the sweep is over (last step, or
    /// the loss has diverged).
    pub fn record(&mut self, loss: f64) -> bool {
        let step = self.curve.len();
        let lr = self.lr(step);
        if !loss.is_finite() {
            return false;
        }
        let beta = self.settings.smoothing;
        self.average = beta * self.average + (1.0 - beta) * loss;
        let average = self.average / (1.0 - beta.powi(step as i32 + 1));
        self.best = self.best.min(average);
        self.curve.push((lr, loss));
        step + 1 < self.steps && average <= self.settings.divergence * self.best
    }

    /// Reads the steepest descent off the curve. Both filters are centred moving averages, so
    /// unlike the exponential average that watches for divergence they add no lag, which would
    /// shift the answer towards larger rates.
    pub fn finish(self) -> Result<LrFinding> {
        let window = (self.curve.len() / 20).max(5);
        if self.curve.len() < 2 * window + 2 {
            return Err(TrainerError::Diverged(format!(
                "learning-rate range test: the loss diverged after {} minibatches, before a trend could be read",
                self.curve.len()
            )));
        }
        let losses: Vec<f64> = self.curve.iter().map(|p| p.1).collect();
        let curve: Vec<LrPoint> = self
            .curve
            .iter()
            .zip(centred_mean(&losses, window))
            .map(|(&(lr, loss), smoothed)| LrPoint { lr, loss, smoothed })
            .collect();
        let slopes: Vec<f64> = curve
            .windows(2)
            .map(|w| w[1].smoothed - w[0].smoothed)
            .collect();
        let filtered = centred_mean(&slopes, window);
        // Only where both windows lie inside the curve; the edges see a truncated average.
        let interior = window..slopes.len() - window;
        let steepest = interior
            .min_by(|a, b| filtered[*a].total_cmp(&filtered[*b]))
            .expect("the curve is longer than two windows");
        let steepest_lr = curve[steepest].lr;
        Ok(LrFinding {
            suggested_lr: round_up_to_power_of_ten(steepest_lr),
            steepest_lr,
            curve,
        })
    }
}

/// Mean of each value's `window` neighbours (fewer at the edges).
fn centred_mean(values: &[f64], window: usize) -> Vec<f64> {
    let half = window / 2;
    (0..values.len())
        .map(|i| {
            let span = &values[i.saturating_sub(half)..(i + half + 1).min(values.len())];
            span.iter().sum::<f64>() / span.len() as f64
        })
        .collect()
}

pub fn round_up_to_power_of_ten(x: f64) -> f64 {
    // The tolerance keeps an exact power (log10 of 1e-3 is -2.9999999999999996) where it is.
    10f64.powf((x.log10() - 1e-9).ceil())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A synthetic loss that is flat at small rates, falls fastest around `knee` and explodes
    /// past `10 × knee`, like the paper's Fig. 3.
    fn synthetic_loss(lr: f64, knee: f64) -> f64 {
        let u = (lr / knee).log10();
        let fall = 1.0 / (1.0 + (-4.0 * u).exp());
        let blow = if u > 1.0 {
            50.0 * (u - 1.0).powi(2)
        } else {
            0.0
        };
        1.0 - 0.9 * fall + blow
    }

    fn run(knee: f64, noise: f64) -> LrFinding {
        let mut sweep = LrSweep::new(LrFinderSettings::default(), 600).unwrap();
        let mut step = 0;
        loop {
            let jitter = noise * ((step as f64 * 12.9898).sin() * 43_758.545).fract();
            if !sweep.record(synthetic_loss(sweep.lr(step), knee) + jitter) {
                break;
            }
            step += 1;
        }
        sweep.finish().unwrap()
    }

    #[test]
    fn rates_rise_exponentially_from_the_start() {
        let sweep = LrSweep::new(LrFinderSettings::default(), 7).unwrap();
        assert_eq!(sweep.lr(0), 1e-6);
        assert!((sweep.lr(6) - 1.0).abs() < 1e-12);
        assert!((sweep.lr(3) - 1e-3).abs() < 1e-12);
    }

    #[test]
    fn steepest_descent_is_found_and_rounded_up() {
        for (knee, expected) in [(3e-4, 1e-3), (2e-5, 1e-4), (5e-3, 1e-2)] {
            let finding = run(knee, 0.02);
            assert!(
                finding.steepest_lr > knee / 3.0 && finding.steepest_lr < knee * 3.0,
                "knee {knee}: steepest {}",
                finding.steepest_lr
            );
            assert_eq!(finding.suggested_lr, expected, "knee {knee}");
            // The sweep stopped on divergence, well before the end of the range.
            assert!(finding.curve.last().unwrap().lr < 1.0);
        }
    }

    #[test]
    fn rounding_keeps_exact_powers() {
        assert_eq!(round_up_to_power_of_ten(1e-3), 1e-3);
        assert_eq!(round_up_to_power_of_ten(1.1e-3), 1e-2);
        assert_eq!(round_up_to_power_of_ten(9e-5), 1e-4);
    }

    #[test]
    fn immediate_divergence_is_an_error() {
        let mut sweep = LrSweep::new(LrFinderSettings::default(), 100).unwrap();
        assert!(sweep.record(1.0));
        assert!(!sweep.record(f64::NAN));
        assert!(sweep.finish().is_err());
    }
}
