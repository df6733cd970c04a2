//! The trained network as a pure-f64 forward pass: what the worker's warm starts fly and the
//! evaluation (`fleet_types::evaluation`) flies as a control law.

use super::mlp::{Activation, DenseLayer};
use super::preprocessing::Preprocessing;
use crate::WorkerError;

/// One dense layer in f64, weights `[inputs][outputs]` as exported, so that each input adds
/// one contiguous row to every output at once: the outputs' sums are independent, and the
/// compiler vectorises across them (a dot product per output is a chain of dependent adds,
/// 4× slower for the warm starts' rollouts), each still summed in input order.
#[derive(Clone, Debug)]
struct Layer {
    inputs: usize,
    outputs: usize,
    weight: Vec<f64>,
    bias: Vec<f64>,
}

/// The trained network as a control law: the exported f32 weights widened to f64 and
/// evaluated without burn. The integrator calls it six times per step, thousands of times per
/// flight, where a tensor call each time would dominate the run.
#[derive(Clone, Debug)]
pub struct NetworkLaw {
    layers: Vec<Layer>,
    activation: Activation,
    preprocessing: Preprocessing,
    width: usize,
}

impl NetworkLaw {
    /// From exported layers (input layer first, `y = x W + b`, `W` `[inputs, outputs]`), with
    /// the scalers of as many inputs and outputs.
    pub fn new(
        layers: &[DenseLayer],
        activation: Activation,
        preprocessing: Preprocessing,
    ) -> Result<Self, WorkerError> {
        let shape = DenseLayer::shape_of(layers);
        if !preprocessing.fits(shape) {
            return Err(WorkerError::invalid(
                "preprocessing",
                format!(
                    "scalers for {:?} do not fit a {shape:?} network",
                    preprocessing.shape()
                ),
            ));
        }
        DenseLayer::check_chain(layers, shape)?;
        let layers: Vec<Layer> = layers
            .iter()
            .map(|l| Layer {
                inputs: l.inputs,
                outputs: l.outputs,
                weight: l.weight.iter().map(|w| f64::from(*w)).collect(),
                bias: l.bias.iter().map(|b| f64::from(*b)).collect(),
            })
            .collect();
        let width = layers
            .iter()
            .map(|l| l.outputs)
            .max()
            .unwrap_or(shape.outputs);
        Ok(Self {
            layers,
            activation,
            preprocessing,
            width: width.max(shape.inputs),
        })
    }

    /// Number of raw inputs the law takes (the state, then the goal where goals are sampled),
    /// whatever features the network sees them through.
    pub fn inputs(&self) -> usize {
        self.preprocessing.raw_inputs()
    }

    /// The network's tanh outputs in [−1, 1], before the target scalers are undone; `x` holds
    /// at least [`NetworkLaw::inputs`] values (the first are taken).
    pub fn scaled_output(&self, x: &[f64]) -> Vec<f64> {
        let mut a = vec![0.0; self.width];
        let mut b = vec![0.0; self.width];
        self.preprocessing
            .scale_inputs(x, &mut a[..self.layers[0].inputs]);
        let last = self.layers.len() - 1;
        for (k, layer) in self.layers.iter().enumerate() {
            let input = &a[..layer.inputs];
            let sums = &mut b[..layer.outputs];
            // −0.0, as `Iterator::sum` starts from, so every bit is the dot product's.
            sums.fill(-0.0);
            for (v, row) in input.iter().zip(layer.weight.chunks_exact(layer.outputs)) {
                for (s, w) in sums.iter_mut().zip(row) {
                    *s += w * v;
                }
            }
            for (out, bias) in sums.iter_mut().zip(&layer.bias) {
                let s = bias + *out;
                *out = if k == last {
                    s.tanh()
                } else {
                    match self.activation {
                        Activation::Relu => s.max(0.0),
                        Activation::Softplus => softplus(s),
                    }
                };
            }
            std::mem::swap(&mut a, &mut b);
        }
        a.truncate(self.layers[last].outputs);
        a
    }

    /// The controls in their units, unclipped.
    pub fn forward(&self, x: &[f64]) -> Vec<f64> {
        let y = self.scaled_output(x);
        y.iter()
            .enumerate()
            .map(|(c, y)| self.preprocessing.unscale_target(c, *y))
            .collect()
    }
}

/// ln(1 + eˣ) without overflow.
fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

#[cfg(test)]
mod tests {
    use super::*;

    const INPUTS: usize = 5;
    const OUTPUTS: usize = 2;

    fn preprocessing() -> Preprocessing {
        Preprocessing {
            input_mean: vec![0.3, -0.1, 0.5, 0.2, 0.01],
            input_std: vec![5.0, 2.0, 5.0, 2.5, 0.4],
            target_mean: vec![4.0, 0.2],
            target_std: vec![2.0, 8.0],
            target_min: vec![-1.9, -4.0],
            target_max: vec![2.6, 4.1],
            features: None,
        }
    }

    #[test]
    fn softplus_is_stable_and_exact() {
        assert_eq!(softplus(800.0), 800.0);
        assert!(softplus(-800.0) >= 0.0 && softplus(-800.0) < 1e-300);
        assert!((softplus(0.3) - (1.0 + 0.3f64.exp()).ln()).abs() < 1e-15);
    }

    #[test]
    fn malformed_layers_are_refused() {
        let l = DenseLayer {
            inputs: INPUTS,
            outputs: OUTPUTS,
            weight: vec![0.0; INPUTS * OUTPUTS],
            bias: vec![0.0; OUTPUTS],
        };
        assert!(NetworkLaw::new(&[l], Activation::Relu, preprocessing()).is_err());
    }

    #[test]
    fn scalers_of_another_shape_are_refused() {
        let dense = |inputs: usize, outputs: usize| DenseLayer {
            inputs,
            outputs,
            weight: vec![0.1; inputs * outputs],
            bias: vec![0.0; outputs],
        };
        let layers = [dense(INPUTS, 4), dense(4, OUTPUTS)];
        assert!(NetworkLaw::new(&layers, Activation::Relu, preprocessing()).is_ok());
        // A cart-pole's 8 inputs and 1 output against the quadcopter's scalers.
        let err = NetworkLaw::new(
            &[dense(8, 4), dense(4, 1)],
            Activation::Relu,
            preprocessing(),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("preprocessing"), "{err}");
    }
}
