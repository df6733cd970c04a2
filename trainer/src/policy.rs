//! A trained network with its scalers: physical state in, physical control out.

use crate::dataset::{INPUTS, OUTPUTS};
use crate::mlp::Mlp;
use crate::preprocessing::Preprocessing;

#[derive(Debug)]
pub struct Policy {
    pub model: Mlp,
    pub preprocessing: Preprocessing,
}

impl Policy {
    /// Controls `[thrust N, pitch rate rad/s]` for states `[x, vx, z, vz, theta]`.
    pub fn controls(&self, states: &[[f64; INPUTS]]) -> Vec<[f64; OUTPUTS]> {
        let p = &self.preprocessing;
        let inputs: Vec<f32> = states
            .iter()
            .flat_map(|s| (0..INPUTS).map(move |c| p.scale_input(c, s[c]) as f32))
            .collect();
        self.model
            .predict(&inputs)
            .chunks_exact(OUTPUTS)
            .map(|u| std::array::from_fn(|c| p.unscale_target(c, f64::from(u[c]))))
            .collect()
    }
}
