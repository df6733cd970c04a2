//! Control profiles (the paper's Fig. 7) and smoothness figures of the closed-loop control
//! signal, so that ReLU and softplus networks compare by a number, not only by eye.
//!
//! The smoothness is any problem's, per control. The profiles are Fig. 7's, the quadcopter's
//! thrust against z and pitch rate against x about its fixed target; a problem whose goals
//! are sampled has no one target to sweep about, so it has none.

use serde::{Deserialize, Serialize};
use worker::dynamics::{QuadcopterParams, State, idx};

use super::flight::Flight;
use super::law::ControlLaw;

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ProfileSettings {
    /// The sweeps run over target ± `half_width` (m).
    pub half_width: f64,
    /// Points per sweep, ends included.
    pub points: usize,
}

impl Default for ProfileSettings {
    fn default() -> Self {
        Self {
            half_width: 1.0,
            points: 201,
        }
    }
}

/// The law's raw (unclipped) output as one coordinate sweeps about the target with the other
/// states at the target's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ControlProfiles {
    /// Offsets from the target, m (the same for both sweeps).
    pub offset: Vec<f64>,
    /// Thrust (N) as z = target z + offset.
    pub thrust_vs_z: Vec<f64>,
    /// Pitch rate (rad/s) as x = target x + offset.
    pub pitch_rate_vs_x: Vec<f64>,
    /// m g, the thrust of equilibrium (the paper's grey line; the pitch rate's is 0).
    pub hover_thrust: f64,
}

pub fn control_profiles<L: ControlLaw + ?Sized>(
    law: &L,
    params: &QuadcopterParams,
    target: &State,
    settings: &ProfileSettings,
) -> ControlProfiles {
    let n = settings.points.max(2);
    let offset: Vec<f64> = (0..n)
        .map(|k| settings.half_width * (2.0 * k as f64 / (n - 1) as f64 - 1.0))
        .collect();
    let sweep = |coordinate: usize, control: usize| -> Vec<f64> {
        offset
            .iter()
            .map(|d| {
                let mut x = *target;
                x[coordinate] += d;
                law.control(0.0, &x)[control]
            })
            .collect()
    };
    ControlProfiles {
        thrust_vs_z: sweep(idx::Z, 0),
        pitch_rate_vs_x: sweep(idx::X, 1),
        offset,
        hover_thrust: params.hover_thrust(),
    }
}

/// Smoothness of the sampled control signals u_k = u(k·dt) of flights, per control (the
/// quadcopter's `[thrust, pitch rate]`), averaged over the flights:
///
/// - `total_variation_per_second`: `Σ_k |u_{k+1} − u_k| / T` (N/s, rad/s²), how much the
///   signal moves per second of flight;
/// - `mean_squared_second_difference`: mean over k of `(u_{k+1} − 2u_k + u_{k−1})²` (N²,
///   rad²/s²) at the stated `dt`. A kink (ReLU) contributes O(dt²) per kink where a smooth
///   signal contributes O(dt⁴) per sample, so compare figures at the same `dt` only.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Smoothness {
    pub flights: usize,
    /// Sampling step, s.
    pub dt: f64,
    pub total_variation_per_second: Vec<f64>,
    pub mean_squared_second_difference: Vec<f64>,
}

/// Smoothness of one signal: (total variation per second, mean squared second difference).
pub fn signal_smoothness(u: &[f64], duration: f64) -> (f64, f64) {
    let tv: f64 = u.windows(2).map(|w| (w[1] - w[0]).abs()).sum();
    let second: Vec<f64> = u
        .windows(3)
        .map(|w| (w[2] - 2.0 * w[1] + w[0]).powi(2))
        .collect();
    let mssd = if second.is_empty() {
        0.0
    } else {
        second.iter().sum::<f64>() / second.len() as f64
    };
    (tv / duration, mssd)
}

/// `None` for no flights. All flights should share one `dt` (the first one's is reported).
pub fn smoothness(flights: &[Flight]) -> Option<Smoothness> {
    let first = flights.first()?;
    let nu = first.u.first().map_or(0, Vec::len);
    let mut tv = vec![0.0; nu];
    let mut mssd = vec![0.0; nu];
    for flight in flights {
        for c in 0..nu {
            let signal: Vec<f64> = flight.u.iter().map(|u| u[c]).collect();
            let (a, b) = signal_smoothness(&signal, flight.final_time());
            tv[c] += a / flights.len() as f64;
            mssd[c] += b / flights.len() as f64;
        }
    }
    Some(Smoothness {
        flights: flights.len(),
        dt: first.dt,
        total_variation_per_second: tv,
        mean_squared_second_difference: mssd,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smoothness_separates_a_kink_from_a_smooth_curve() {
        let dt = 0.01;
        let t: Vec<f64> = (0..=200).map(|k| k as f64 * dt).collect();
        // |t − 1| has a kink; (t − 1)² has the same total variation on [0, 2].
        let kink: Vec<f64> = t.iter().map(|t| (t - 1.0).abs()).collect();
        let smooth: Vec<f64> = t.iter().map(|t| (t - 1.0).powi(2)).collect();
        let (tv_kink, ms_kink) = signal_smoothness(&kink, 2.0);
        let (tv_smooth, ms_smooth) = signal_smoothness(&smooth, 2.0);
        assert!((tv_kink - 1.0).abs() < 1e-12 && (tv_smooth - 1.0).abs() < 1e-9);
        // Kink: one second difference of 2 dt among 199; parabola: 2 dt² everywhere.
        assert!((ms_kink - (2.0 * dt).powi(2) / 199.0).abs() < 1e-15);
        assert!((ms_smooth - (2.0 * dt * dt).powi(2)).abs() < 1e-15);
        assert!(ms_kink > 10.0 * ms_smooth);
    }

    #[test]
    fn profiles_sweep_one_coordinate_about_the_target() {
        let params = QuadcopterParams::default();
        let law = |_t: f64, s: &[f64]| -> Vec<f64> { vec![s[2] + 10.0 * s[1], s[0] + 10.0 * s[3]] };
        let target = [1.0, 0.0, 2.0, 0.0, 0.0];
        let p = control_profiles(&law, &params, &target, &ProfileSettings::default());
        assert_eq!(p.offset.len(), 201);
        assert_eq!(
            (p.offset[0], p.offset[100], p.offset[200]),
            (-1.0, 0.0, 1.0)
        );
        assert_eq!((p.thrust_vs_z[0], p.thrust_vs_z[200]), (1.0, 3.0));
        assert_eq!((p.pitch_rate_vs_x[0], p.pitch_rate_vs_x[200]), (0.0, 2.0));
    }
}
