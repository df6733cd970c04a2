//! Control laws the evaluation flies: the trained network through a pure-f64 forward pass, or
//! anything else that maps a network input (and, for test fixtures, a time) to the controls.

pub use worker::policy::NetworkLaw;

/// u = π(t, input), the problem's nu controls before clipping: the flight clips to the
/// control bounds, as the vehicle would. The input is the network's
/// ([`crate::dataset::Columns::inputs`]): the state, then the goal where the problem's goals
/// are sampled.
///
/// A state feedback ignores `t`. Time enters only so that fixtures can replay open-loop
/// controls (the optimal controls of a solved trajectory) through the same machinery; the
/// equilibrium and the profiles evaluate laws at `t = 0`.
pub trait ControlLaw: Sync {
    fn control(&self, t: f64, input: &[f64]) -> Vec<f64>;
}

impl<F> ControlLaw for F
where
    F: Fn(f64, &[f64]) -> Vec<f64> + Sync,
{
    fn control(&self, t: f64, input: &[f64]) -> Vec<f64> {
        self(t, input)
    }
}

impl ControlLaw for NetworkLaw {
    fn control(&self, _t: f64, input: &[f64]) -> Vec<f64> {
        self.forward(input)
    }
}
