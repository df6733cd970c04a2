//! First guesses from flat outputs, for vehicles whose position is one (the 2-D quadcopter,
//! the planar quadrotor): the position as a cubic from the start's position and velocity to
//! the goal's, the attitude and thrust its acceleration needs, and the rates their slopes. The
//! pieces every such guess shares live here; each problem's module solves its own dynamics
//! for the controls.

/// The cubic in s = t / T ∈ [0, 1] from position p₀ at velocity v₀ to p₁ at v₁ over T =
/// `t_final` s: its position, velocity and acceleration at s (Hermite's basis).
pub(super) fn cubic(p0: f64, v0: f64, p1: f64, v1: f64, t_final: f64, s: f64) -> [f64; 3] {
    let (s2, s3) = (s * s, s * s * s);
    let (m0, m1) = (v0 * t_final, v1 * t_final);
    let position = (2.0 * s3 - 3.0 * s2 + 1.0) * p0
        + (s3 - 2.0 * s2 + s) * m0
        + (3.0 * s2 - 2.0 * s3) * p1
        + (s3 - s2) * m1;
    let slope = (6.0 * s2 - 6.0 * s) * (p0 - p1)
        + (3.0 * s2 - 4.0 * s + 1.0) * m0
        + (3.0 * s2 - 2.0 * s) * m1;
    let curvature = (12.0 * s - 6.0) * (p0 - p1) + (6.0 * s - 4.0) * m0 + (6.0 * s - 2.0) * m1;
    [position, slope / t_final, curvature / (t_final * t_final)]
}

/// `values` at `times` (from 0 to T, the last) bent by (1 − s)² and s² terms, s = t / T, so
/// that they start at `start` and end at `end`: the attitude the path needs, moved onto the
/// start's and the goal's.
pub(super) fn bent(values: &[f64], times: &[f64], start: f64, end: f64) -> Vec<f64> {
    let (Some(&first), Some(&last), Some(&t_final)) = (values.first(), values.last(), times.last())
    else {
        return Vec::new();
    };
    values
        .iter()
        .zip(times)
        .map(|(v, t)| {
            let s = t / t_final;
            v + ((start - first) * (1.0 - s).powi(2) + (end - last) * s * s)
        })
        .collect()
}

/// Each value's slope between its neighbouring times, one-sided at the ends.
pub(super) fn slopes(values: &[f64], times: &[f64]) -> Vec<f64> {
    let last = values.len().saturating_sub(1);
    (0..values.len())
        .map(|j| {
            let (a, b) = (j.saturating_sub(1), (j + 1).min(last));
            (values[b] - values[a]) / (times[b] - times[a])
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The cubic meets both ends' positions and velocities, and its velocity and acceleration
    /// are its position's derivatives (central differences).
    #[test]
    fn the_cubic_meets_its_ends_and_differentiates() {
        let (p0, v0, p1, v1, t) = (1.5, -2.0, -0.5, 0.7, 2.4);
        let close = |a: f64, b: f64, tol: f64| assert!((a - b).abs() < tol, "{a} vs {b}");
        let [x, v, _] = cubic(p0, v0, p1, v1, t, 0.0);
        close(x, p0, 1e-14);
        close(v, v0, 1e-14);
        let [x, v, _] = cubic(p0, v0, p1, v1, t, 1.0);
        close(x, p1, 1e-14);
        close(v, v1, 1e-14);
        let h = 1e-5;
        for s in [0.1, 0.45, 0.9] {
            let [_, v, a] = cubic(p0, v0, p1, v1, t, s);
            let at = |s: f64| cubic(p0, v0, p1, v1, t, s);
            close(v, (at(s + h)[0] - at(s - h)[0]) / (2.0 * h * t), 1e-8);
            close(a, (at(s + h)[1] - at(s - h)[1]) / (2.0 * h * t), 1e-8);
        }
    }

    /// A bent path starts and ends where it is told; slopes are exact on a line.
    #[test]
    fn bending_moves_the_ends_and_slopes_follow_a_line() {
        let times = [0.0, 0.5, 1.0, 2.0];
        let bent = bent(&[0.2, 0.4, 0.1, -0.3], &times, 1.0, 0.0);
        assert_eq!((bent[0], bent[3]), (1.0, 0.0));
        let line: Vec<f64> = times.iter().map(|t| 3.0 * t - 1.0).collect();
        assert!(
            slopes(&line, &times)
                .iter()
                .all(|s| (s - 3.0).abs() < 1e-12)
        );
    }
}
