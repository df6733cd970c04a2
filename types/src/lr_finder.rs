//! Learning-rate range test (Smith 2017, as in the paper): train with the rate rising
//! exponentially every minibatch from 1e-6, smooth the loss, take the rate where the smoothed
//! loss falls fastest, and round it up to a power of ten, or down where the sweep saw the loss
//! turn ragged before that power.
//!
//! The sweep is a fixed number of minibatches whatever the dataset's size, where the paper
//! says "a single epoch": over an epoch of M = 200,000 trajectories (18,000 minibatches) the
//! network trains for thousands of steps at rates near 1e-5, so the loss has mostly fallen
//! before the rate is large and the steepest descent lands at 1e-5; the answer scaled with
//! the epoch's length (docs/ARCHITECTURE.md has the figures).

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LrFinderSettings {
    pub start_lr: f64,
    pub end_lr: f64,
    /// Minibatches of the sweep (reshuffled epochs when the training set is smaller).
    pub steps: usize,
    /// The sweep stops once the loss's exponential moving average (spanning the same
    /// `window` as the analysis) exceeds this multiple of its minimum.
    pub divergence: f64,
}

impl Default for LrFinderSettings {
    fn default() -> Self {
        Self {
            start_lr: 1e-6,
            end_lr: 1.0,
            steps: 250,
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
    /// `steepest_lr` rounded up to a power of ten, or down where the loss had turned ragged
    /// below that power: the initial rate of the full run.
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
    pub fn new(settings: LrFinderSettings) -> Result<Self> {
        let steps = settings.steps;
        if !(settings.start_lr > 0.0 && settings.end_lr > settings.start_lr) {
            return Err(Error::setting(
                "lr_finder",
                format!(
                    "needs 0 < start_lr < end_lr, got {} and {}",
                    settings.start_lr, settings.end_lr
                ),
            ));
        }
        if steps < 2 {
            return Err(Error::setting(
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
        let beta = 1.0 - 2.0 / (window(self.steps) as f64 + 1.0);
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
        let window = window(self.steps);
        if self.curve.len() < 2 * window + 2 {
            return Err(Error::Diverged(format!(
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
        // The fall that matters ends where the smoothed loss bottoms out before it first turns
        // ragged: past that point Adam's bounded steps keep the loss noisy rather than
        // exploding (the outputs are bounded by tanh), a later dip can even undercut the
        // bottom, and the recovery after a spike would read as a steep descent. Only where
        // both windows lie inside the curve.
        let fall = end_of_fall(&curve);
        let steepest = (window..fall.bottom.min(slopes.len() - window))
            .min_by(|a, b| filtered[*a].total_cmp(&filtered[*b]))
            .filter(|i| filtered[*i] < 0.0)
            .ok_or_else(|| {
                Error::Diverged(format!(
                    "learning-rate range test: the loss did not fall at any rate from {:e} to {:e}",
                    curve[0].lr,
                    curve[curve.len() - 1].lr
                ))
            })?;
        let steepest_lr = curve[steepest].lr;
        // Rounding up may carry the rate past the bottom, which is harmless while the loss
        // there is still near its low, but not at a rate where the sweep saw it turn ragged or
        // that it never tried: from such a rate a fresh network saturates (docs/ARCHITECTURE.md).
        let up = round_up_to_power_of_ten(steepest_lr);
        let suggested_lr = if up < fall.ragged_lr { up } else { up / 10.0 };
        Ok(LrFinding {
            suggested_lr,
            steepest_lr,
            curve,
        })
    }
}

/// A smoothed loss this many times its lowest value so far has turned ragged.
const RAGGED: f64 = 1.1;

/// Where the fall of the smoothed loss ends.
struct Fall {
    /// Index of the lowest smoothed loss before it first rises past [`RAGGED`] times the
    /// lowest so far; of the lowest of all if it never does.
    bottom: usize,
    /// The first rate at which it did rise past that; the sweep's last rate if it never did,
    /// since no higher rate was tried.
    ragged_lr: f64,
}

fn end_of_fall(curve: &[LrPoint]) -> Fall {
    let mut lowest = 0;
    for (i, p) in curve.iter().enumerate() {
        if p.smoothed < curve[lowest].smoothed {
            lowest = i;
        }
        if p.smoothed > RAGGED * curve[lowest].smoothed {
            return Fall {
                bottom: lowest,
                ragged_lr: p.lr,
            };
        }
    }
    Fall {
        bottom: lowest,
        ragged_lr: curve[curve.len() - 1].lr,
    }
}

/// Width of the moving averages: a twentieth of the sweep, so that it spans the same fraction
/// of the rate range however long an epoch is.
fn window(steps: usize) -> usize {
    (steps / 20).max(5)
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

    fn settings(steps: usize) -> LrFinderSettings {
        LrFinderSettings {
            steps,
            ..LrFinderSettings::default()
        }
    }

    fn run(knee: f64, noise: f64) -> LrFinding {
        let mut sweep = LrSweep::new(settings(600)).unwrap();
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
        let sweep = LrSweep::new(settings(7)).unwrap();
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

    /// The sweep of `steps` minibatches over `loss(step, lr)`, read off.
    fn sweep_over(steps: usize, loss: impl Fn(usize, f64) -> f64) -> LrFinding {
        let mut sweep = LrSweep::new(settings(steps)).unwrap();
        for step in 0..steps {
            if !sweep.record(loss(step, sweep.lr(step))) {
                break;
            }
        }
        sweep.finish().unwrap()
    }

    #[test]
    fn recovery_from_a_spike_past_the_bottom_is_not_the_answer() {
        // Adam at high rates: the loss stops falling at 1e-3 and then spikes and recovers
        // without ever exploding, as seen on the quadcopter data.
        let finding = sweep_over(264, |step, lr| {
            let spike = if step % 40 == 39 && lr > 2e-3 {
                5.0
            } else {
                1.0
            };
            synthetic_loss(lr.min(3e-3), 3e-4) * spike
        });
        assert_eq!(
            finding.suggested_lr, 1e-3,
            "steepest {:e}",
            finding.steepest_lr
        );
    }

    #[test]
    fn a_dip_after_the_loss_turned_ragged_is_not_the_answer() {
        // Softplus at high rates: the loss bottoms out at 1.5e-3, jumps, and at 1.5e-2 drops
        // sharply below that bottom, where it stays to the end of the sweep. Read up to the
        // lowest point of all, that drop would be the steepest descent (1.5e-2, rate 1e-1).
        let bottom = synthetic_loss(1.5e-3, 3e-4);
        let finding = sweep_over(250, |_, lr| {
            if lr < 1.5e-3 {
                synthetic_loss(lr, 3e-4)
            } else if lr < 1.5e-2 {
                bottom + 0.3
            } else {
                0.8 * bottom
            }
        });
        assert_eq!(
            finding.suggested_lr, 1e-3,
            "steepest {:e}",
            finding.steepest_lr
        );
    }

    /// A fall steepest near 2.4e-2 that bottoms out at 4.2e-2, after which the loss is
    /// `after(lr)` times the bottom.
    fn fall_to_4e_2(after: impl Fn(f64) -> f64) -> LrFinding {
        sweep_over(250, |_, lr| {
            let bottom = synthetic_loss(4.2e-2, 2.4e-2);
            if lr < 4.2e-2 {
                synthetic_loss(lr, 2.4e-2)
            } else {
                bottom * after(lr)
            }
        })
    }

    #[test]
    fn rounding_up_stops_short_of_where_the_loss_turned_ragged() {
        // TOC softplus at M = 50,000: rounded up to 1e-1, the rate saturated the network.
        let ragged = fall_to_4e_2(|lr| 1.0 + 10.0 * (lr / 4.2e-2 - 1.0));
        // Still near its low at 1e-1, the loss keeps the power above.
        let calm = fall_to_4e_2(|lr| 1.0 + 0.05 * (lr / 4.2e-2 - 1.0).min(1.0));
        for (finding, suggested) in [(ragged, 1e-2), (calm, 1e-1)] {
            assert!(
                (1.5e-2..4.2e-2).contains(&finding.steepest_lr),
                "steepest {:e}",
                finding.steepest_lr
            );
            assert_eq!(finding.suggested_lr, suggested);
        }
    }

    /// The stored range tests of docs/reproduce (losses as recorded) read off again: the
    /// rates the full-scale runs trained from, and 1e-3 for TOC softplus (at M = 10,000 and
    /// 200,000), whose loss turns ragged at 2e-3 and drops again at 2e-2 (trained from 1e-2,
    /// the network saturated).
    #[test]
    fn stored_range_tests_read_off_as_expected() {
        let docs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/reproduce");
        for (file, trained_from) in [
            ("qoc/lr-qoc-100x3-relu.csv", 1e-3),
            ("qoc/lr-qoc-100x3-softplus.csv", 1e-3),
            ("qoc/lr-qoc-100x1-relu.csv", 1e-3),
            ("qoc/lr-qoc-100x2-relu.csv", 1e-3),
            ("qoc-min-delta-0/lr-qoc-100x3-relu.csv", 1e-3),
            ("qoc-min-delta-0/lr-qoc-100x3-softplus.csv", 1e-3),
            ("qoc-min-delta-0/lr-qoc-100x1-relu.csv", 1e-3),
            ("qoc-min-delta-0/lr-qoc-100x2-relu.csv", 1e-3),
            ("toc-50k/lr-toc-100x3-relu.csv", 1e-3),
            ("toc-50k/lr-toc-100x1-relu.csv", 1e-2),
            ("toc-50k/lr-toc-100x2-relu.csv", 1e-2),
            ("toc/lr-toc-100x3-relu.csv", 1e-3),
            ("toc/lr-toc-100x1-relu.csv", 1e-2),
            ("toc/lr-toc-100x2-relu.csv", 1e-2),
            ("toc/lr-toc-100x3-softplus.csv", 1e-3),
            ("toc-10k/lr-toc-100x3-softplus.csv", 1e-3),
        ] {
            let text = std::fs::read_to_string(docs.join(file)).unwrap();
            let mut sweep = LrSweep::new(LrFinderSettings::default()).unwrap();
            for (step, line) in text.lines().skip(1).enumerate() {
                let mut fields = line.split(',').map(|f| f.parse::<f64>().unwrap());
                let (lr, loss) = (fields.next().unwrap(), fields.next().unwrap());
                assert!(
                    (sweep.lr(step) / lr - 1.0).abs() < 1e-9,
                    "{file}: step {step}"
                );
                sweep.record(loss);
            }
            let finding = sweep.finish().unwrap();
            assert_eq!(finding.suggested_lr, trained_from, "{file}");
        }
    }

    #[test]
    fn a_loss_that_never_falls_is_an_error() {
        let mut sweep = LrSweep::new(settings(200)).unwrap();
        let mut step = 0;
        while sweep.record(1.0 + step as f64 * 1e-3) {
            step += 1;
        }
        let e = sweep.finish().unwrap_err().to_string();
        assert!(e.contains("did not fall"), "{e}");
    }

    #[test]
    fn rounding_keeps_exact_powers() {
        assert_eq!(round_up_to_power_of_ten(1e-3), 1e-3);
        assert_eq!(round_up_to_power_of_ten(1.1e-3), 1e-2);
        assert_eq!(round_up_to_power_of_ten(9e-5), 1e-4);
    }

    #[test]
    fn immediate_divergence_is_an_error() {
        let mut sweep = LrSweep::new(settings(100)).unwrap();
        assert!(sweep.record(1.0));
        assert!(!sweep.record(f64::NAN));
        assert!(sweep.finish().is_err());
    }
}
