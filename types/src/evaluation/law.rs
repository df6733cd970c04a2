//! Control laws the evaluation flies: the trained network through a pure-f64 forward pass, or
//! anything else that maps a state (and, for test fixtures, a time) to a control.

use worker::dynamics::{Control, State};

use crate::dataset::{INPUTS, OUTPUTS};
use crate::error::Result;
use crate::mlp::{Activation, DenseLayer};
use crate::preprocessing::Preprocessing;

/// u = π(t, x), before clipping: the flight clips to the actuator limits, as the vehicle would.
///
/// A state feedback ignores `t`. Time enters only so that fixtures can replay open-loop
/// controls (the optimal controls of a solved trajectory) through the same machinery; the
/// equilibrium and the profiles evaluate laws at `t = 0`.
pub trait ControlLaw: Sync {
    fn control(&self, t: f64, x: &State) -> Control;
}

impl<F> ControlLaw for F
where
    F: Fn(f64, &State) -> Control + Sync,
{
    fn control(&self, t: f64, x: &State) -> Control {
        self(t, x)
    }
}

/// One dense layer in f64, weights transposed to `[outputs][inputs]` so each output is one
/// contiguous dot product.
#[derive(Clone, Debug)]
struct Layer {
    inputs: usize,
    outputs: usize,
    weight_t: Vec<f64>,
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
    /// From exported layers (input layer first, `y = x W + b`, `W` `[inputs, outputs]`).
    pub fn new(
        layers: &[DenseLayer],
        activation: Activation,
        preprocessing: Preprocessing,
    ) -> Result<Self> {
        DenseLayer::check_chain(layers)?;
        let layers: Vec<Layer> = layers
            .iter()
            .map(|l| {
                let mut weight_t = vec![0.0; l.inputs * l.outputs];
                for i in 0..l.inputs {
                    for o in 0..l.outputs {
                        weight_t[o * l.inputs + i] = f64::from(l.weight[i * l.outputs + o]);
                    }
                }
                Layer {
                    inputs: l.inputs,
                    outputs: l.outputs,
                    weight_t,
                    bias: l.bias.iter().map(|b| f64::from(*b)).collect(),
                }
            })
            .collect();
        let width = layers.iter().map(|l| l.outputs).max().unwrap_or(OUTPUTS);
        Ok(Self {
            layers,
            activation,
            preprocessing,
            width: width.max(INPUTS),
        })
    }

    /// The network's tanh outputs in [−1, 1], before the target scalers are undone.
    pub fn scaled_output(&self, x: &State) -> [f64; OUTPUTS] {
        let mut a = vec![0.0; self.width];
        let mut b = vec![0.0; self.width];
        for (c, v) in a.iter_mut().take(INPUTS).enumerate() {
            *v = self.preprocessing.scale_input(c, x[c]);
        }
        let last = self.layers.len() - 1;
        for (k, layer) in self.layers.iter().enumerate() {
            let input = &a[..layer.inputs];
            let rows = layer.weight_t.chunks_exact(layer.inputs);
            for ((out, w), bias) in b.iter_mut().zip(rows).zip(&layer.bias) {
                let s = bias + w.iter().zip(input).map(|(w, v)| w * v).sum::<f64>();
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
        [a[0], a[1]]
    }

    /// Controls `[thrust N, pitch rate rad/s]`, unclipped.
    pub fn forward(&self, x: &State) -> Control {
        let y = self.scaled_output(x);
        std::array::from_fn(|c| self.preprocessing.unscale_target(c, y[c]))
    }
}

/// ln(1 + eˣ) without overflow.
fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

impl ControlLaw for NetworkLaw {
    fn control(&self, _t: f64, x: &State) -> Control {
        self.forward(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn preprocessing() -> Preprocessing {
        Preprocessing {
            input_mean: [0.3, -0.1, 0.5, 0.2, 0.01],
            input_std: [5.0, 2.0, 5.0, 2.5, 0.4],
            target_mean: [4.0, 0.2],
            target_std: [2.0, 8.0],
            target_min: [-1.9, -4.0],
            target_max: [2.6, 4.1],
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
}
