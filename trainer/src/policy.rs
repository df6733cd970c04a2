//! A trained network with its scalers: physical input (the state, and the goal where goals
//! are sampled) in, physical controls out.

use crate::error::Result;
use crate::mlp::Mlp;
use crate::preprocessing::Preprocessing;
use fleet_types::evaluation::law::NetworkLaw;

#[derive(Debug)]
pub struct Policy {
    pub model: Mlp,
    pub preprocessing: Preprocessing,
}

impl Policy {
    /// The controls, in the problem's units, for each network input (in the units of its
    /// columns, as many values as the network takes).
    pub fn controls(&self, inputs: &[Vec<f64>]) -> Vec<Vec<f64>> {
        let p = &self.preprocessing;
        let mut row = vec![0.0; p.shape().inputs];
        let scaled: Vec<f32> = inputs
            .iter()
            .flat_map(|s| {
                p.scale_inputs(s, &mut row);
                row.iter().map(|v| *v as f32).collect::<Vec<_>>()
            })
            .collect();
        self.model
            .predict(&scaled)
            .chunks_exact(self.model.shape().outputs)
            .map(|u| {
                u.iter()
                    .enumerate()
                    .map(|(c, v)| p.unscale_target(c, f64::from(*v)))
                    .collect()
            })
            .collect()
    }

    /// The same network as a pure-f64 law, for flying.
    pub fn law(&self) -> Result<NetworkLaw> {
        Ok(NetworkLaw::new(
            &self.model.layers(),
            self.model.activation(),
            self.preprocessing.clone(),
        )?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mlp::{Activation, MlpSpec, QUADCOPTER};
    use burn::tensor::Device;
    use fleet_types::dataset::Columns;
    use fleet_types::evaluation::law::ControlLaw;

    const INPUTS: usize = QUADCOPTER.inputs;
    const OUTPUTS: usize = QUADCOPTER.outputs;

    /// Scalers fitted on a spread of states and controls.
    fn preprocessing() -> Preprocessing {
        let rows = 50;
        let inputs: Vec<f32> = (0..rows * INPUTS)
            .map(|i| (0.37 * i as f32).sin() * 5.0)
            .collect();
        let targets: Vec<f32> = (0..rows * OUTPUTS)
            .map(|i| 4.0 + (0.23 * i as f32).cos() * 3.0)
            .collect();
        let rows: Vec<u32> = (0..rows as u32).collect();
        let quadcopter = Columns::for_problem("quadcopter").unwrap();
        fleet_types::preprocessing::fit(&inputs, &targets, &rows, &quadcopter).unwrap()
    }

    #[test]
    fn f64_forward_pass_matches_burn() {
        let states: Vec<Vec<f64>> = (0..300)
            .map(|i| {
                let f = i as f64;
                vec![
                    10.0 * (0.37 * f).sin(),
                    5.0 * (0.11 * f).cos(),
                    10.0 * (0.23 * f + 1.0).sin(),
                    5.0 * (0.07 * f).sin(),
                    0.7 * (0.19 * f).cos(),
                ]
            })
            .collect();
        for activation in [Activation::Relu, Activation::Softplus] {
            let spec = MlpSpec {
                units: 32,
                layers: 3,
                activation,
            };
            let policy = Policy {
                model: Mlp::init(&spec, QUADCOPTER, 5, &Device::flex()).unwrap(),
                preprocessing: preprocessing(),
            };
            let law = policy.law().unwrap();
            let burn = policy.controls(&states);
            let mut worst = 0.0f64;
            for (s, b) in states.iter().zip(&burn) {
                let u = law.control(0.0, s);
                for c in 0..OUTPUTS {
                    worst = worst.max((u[c] - b[c]).abs() / (1.0 + b[c].abs()));
                }
            }
            eprintln!("{activation}: worst relative difference to burn {worst:.2e}");
            // burn runs in f32 (inputs rounded to f32, f32 accumulation): measured 2e-6 (ReLU), 3e-7 (softplus).
            assert!(
                worst < 1e-5,
                "{activation}: worst relative difference {worst:e}"
            );
        }
    }
}
