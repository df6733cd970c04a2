//! The Crazyflie 2.x that safe-control-gym's quadrotors fly (`DroneModel.CF2X`, the default of
//! `gym_pybullet_drones/base_aviary.py` l.58): its URDF constants (`assets/cf2x.urdf` l.5,
//! l.11-12) and motor model (base_aviary.py l.77, l.548-558), shared by `planar-quadrotor`
//! and `quadrotor3d`.

/// Mass, kg.
pub(super) const MASS: f64 = 0.027;
/// g, m/s².
pub(super) const GRAVITY: f64 = 9.8;
/// Arm length L, m.
pub(super) const ARM: f64 = 0.0397;
/// Moments of inertia about the body axes, kg m².
pub(super) const IXX: f64 = 1.4e-5;
pub(super) const IYY: f64 = 1.4e-5;
pub(super) const IZZ: f64 = 2.17e-5;
/// Thrust coefficient, N/rpm².
const KF: f64 = 3.16e-10;
/// Drag-torque coefficient, N m/rpm².
const KM: f64 = 7.94e-12;
/// Yaw torque per newton of thrust, γ = KM/KF, m (scg quadrotor.py l.522).
pub(super) const GAMMA: f64 = KM / KF;

/// `[low, high]` of one control, N: the thrust of `motors` motors between the PWM limits
/// 20000 and 65535, through rpm = 0.2685 PWM + 4070.3 and thrust = KF rpm² per motor, cast
/// to f32 as scg's `physical_action_bounds` are (scg quadrotor.py l.622-626).
pub(super) fn thrust_bounds(motors: f64) -> [f64; 2] {
    [20000.0, 65535.0].map(|pwm: f64| {
        let rpm = 0.2685 * pwm + 4070.3;
        (KF * motors * rpm * rpm) as f32 as f64
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// docs/gcimopt-sources.md's values: 0.05632337 / 0.29668289 N for a side of two motors,
    /// 0.028161687 / 0.14834144 N for one motor.
    #[test]
    fn thrust_bounds_are_safe_control_gyms() {
        let close = |a: [f64; 2], b: [f64; 2]| {
            assert!(
                a.iter().zip(&b).all(|(a, b)| (a - b).abs() < 1e-8),
                "{a:?} vs {b:?}"
            )
        };
        close(thrust_bounds(2.0), [0.05632337, 0.29668289]);
        close(thrust_bounds(1.0), [0.028161687, 0.14834144]);
    }
}
