//! Stability time (the paper's Table 1): for each radius r, the first time a flight enters
//! the Chebyshev ball `B_r(x_e) = {x : maxᵢ |xᵢ − x_e,ᵢ| < r}` around the equilibrium,
//! averaged over flights from the test initial states.
//!
//! Each flight runs for `horizon` seconds. Its Chebyshev distance to x_e is scanned on a grid
//! of step `scan_dt`; the first grid interval that crosses r is refined by bisection on the
//! integrator's dense output, so the time is as accurate as the flight (not the grid). A
//! flight that dips into the ball and out again between two grid points is not seen: keep
//! `scan_dt` well below the closed loop's time constants. A flight that has not entered
//! by the horizon is counted as never entered and left out of the mean.

use serde::{Deserialize, Serialize};

use super::flight::{FlightSettings, Plant, integrate};
use super::law::ControlLaw;
use super::optimality::Spread;
use super::parallel_map;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct StabilitySettings {
    /// Ball radii, in the state's mixed units (the quadcopter's m, m/s, rad).
    pub radii: Vec<f64>,
    /// Flight length, s.
    pub horizon: f64,
    /// Grid on which the distance is scanned before bisection, s.
    pub scan_dt: f64,
}

impl Default for StabilitySettings {
    fn default() -> Self {
        Self {
            radii: vec![1e-1, 1e-2, 1e-3, 1e-4, 1e-5],
            horizon: 30.0,
            scan_dt: 1e-2,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RadiusStability {
    pub radius: f64,
    /// Flights that entered the ball within the horizon.
    pub entered: usize,
    pub never_entered: usize,
    /// Spread of the entry times of the flights that entered; `None` if none did.
    pub time: Option<Spread>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FlightFailure {
    pub id: i64,
    pub x0: Vec<f64>,
    pub reason: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stability {
    pub equilibrium: Vec<f64>,
    pub horizon: f64,
    /// Flights attempted.
    pub flights: usize,
    /// Flights the integrator could not complete (not counted under any radius).
    pub failures: Vec<FlightFailure>,
    pub radii: Vec<RadiusStability>,
}

pub fn chebyshev(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()))
}

/// First time `distance(t) < r` on `[0, horizon]`: `samples` are `distance` on a uniform grid
/// over `[0, horizon]`; a crossing between grid points is refined by bisection on `distance`.
pub fn first_entry(
    samples: &[f64],
    horizon: f64,
    r: f64,
    distance: impl Fn(f64) -> f64,
) -> Option<f64> {
    let k = samples.iter().position(|d| *d < r)?;
    if k == 0 {
        return Some(0.0);
    }
    let n = (samples.len() - 1) as f64;
    let (mut lo, mut hi) = (horizon * (k - 1) as f64 / n, horizon * k as f64 / n);
    // 60 halvings take any grid interval below f64 resolution.
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if distance(mid) < r {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    Some(hi)
}

/// Entry times per radius of one flight from `x0`.
fn entry_times<L: ControlLaw + ?Sized>(
    law: &L,
    plant: Plant<'_>,
    x_e: &[f64],
    x0: &[f64],
    settings: &StabilitySettings,
    flight: &FlightSettings,
) -> crate::Result<Vec<Option<f64>>> {
    let trajectory = integrate(law, plant, x0, settings.horizon, flight)?;
    let n = (settings.horizon / settings.scan_dt).round().max(1.0) as usize;
    let samples: Vec<f64> = (0..=n)
        .map(|k| {
            let t = settings.horizon * k as f64 / n as f64;
            chebyshev(&trajectory.state(t), x_e)
        })
        .collect();
    Ok(settings
        .radii
        .iter()
        .map(|&r| {
            first_entry(&samples, settings.horizon, r, |t| {
                chebyshev(&trajectory.state(t), x_e)
            })
        })
        .collect())
}

/// Stability times of `law` flown through `plant` about `x_e` from each `(id, x0)`, on
/// `threads` threads.
pub fn stability<L: ControlLaw + ?Sized>(
    law: &L,
    plant: Plant<'_>,
    x_e: &[f64],
    initial: &[(i64, Vec<f64>)],
    settings: &StabilitySettings,
    flight: &FlightSettings,
    threads: usize,
) -> Stability {
    let results = parallel_map(initial, threads, |(_, x0)| {
        entry_times(law, plant, x_e, x0, settings, flight)
    });
    let mut failures = Vec::new();
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); settings.radii.len()];
    let mut flown = 0;
    for ((id, x0), result) in initial.iter().zip(results) {
        match result {
            Ok(entries) => {
                flown += 1;
                for (column, entry) in times.iter_mut().zip(entries) {
                    column.extend(entry);
                }
            }
            Err(e) => failures.push(FlightFailure {
                id: *id,
                x0: x0.clone(),
                reason: e.to_string(),
            }),
        }
    }
    Stability {
        equilibrium: x_e.to_vec(),
        horizon: settings.horizon,
        flights: initial.len(),
        failures,
        radii: settings
            .radii
            .iter()
            .zip(times)
            .map(|(&radius, t)| RadiusStability {
                radius,
                entered: t.len(),
                never_entered: flown - t.len(),
                time: Spread::of(&t),
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_entry_is_refined_between_grid_points() {
        // d(t) = 1 − t on [0, 1], sampled on 4 intervals; enters r = 0.3 at t = 0.7.
        let d = |t: f64| 1.0 - t;
        let samples: Vec<f64> = (0..=4).map(|k| d(k as f64 / 4.0)).collect();
        let t = first_entry(&samples, 1.0, 0.3, d).unwrap();
        assert!((t - 0.7).abs() < 1e-12, "{t}");
        assert_eq!(first_entry(&samples, 1.0, 2.0, d), Some(0.0));
        assert_eq!(first_entry(&samples, 1.0, -1.0, d), None);
        assert_eq!(chebyshev(&[1.0, -3.0, 0.0, 0.0, 0.5], &[0.0; 5]), 3.0);
    }
}
