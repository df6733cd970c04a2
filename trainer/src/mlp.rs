//! The policy network: the problem's input (the state, and the goal where goals are sampled)
//! → `layers` × `units` hidden (ReLU or softplus) → its controls through tanh, with
//! Xavier-uniform weights and zero biases (Keras' defaults, as in the paper).

use burn::module::{Module, Param};
use burn::nn::Linear;
use burn::tensor::activation::{relu, softplus, tanh};
use burn::tensor::{Device, Tensor, TensorData};
use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};

use crate::error::Result;
pub use fleet_types::mlp::{Activation, DenseLayer, MlpSpec, NetworkShape};

#[derive(Module, Debug)]
pub struct Mlp {
    hidden: Vec<Linear>,
    output: Linear,
    #[module(skip)]
    activation: Activation,
}

impl Mlp {
    /// Xavier-uniform weights drawn from a seeded ChaCha8 stream, so the initial network is a
    /// function of the seed alone (burn's device RNG is shared by every thread of the process).
    pub fn init(spec: &MlpSpec, shape: NetworkShape, seed: u64, device: &Device) -> Result<Self> {
        spec.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let layers = spec
            .widths(shape)
            .windows(2)
            .map(|w| {
                let (inputs, outputs) = (w[0], w[1]);
                let limit = (6.0 / (inputs + outputs) as f64).sqrt();
                let weight = (0..inputs * outputs)
                    .map(|_| ((unit_interval(&mut rng) * 2.0 - 1.0) * limit) as f32)
                    .collect();
                DenseLayer {
                    inputs,
                    outputs,
                    weight,
                    bias: vec![0.0; outputs],
                }
            })
            .collect();
        Self::from_layers(layers, spec.activation, device)
    }

    /// Rebuilds a network from exported layers (input layer first).
    pub fn from_layers(
        layers: Vec<DenseLayer>,
        activation: Activation,
        device: &Device,
    ) -> Result<Self> {
        DenseLayer::check_chain(&layers, DenseLayer::shape_of(&layers))?;
        let mut linears: Vec<Linear> = layers
            .into_iter()
            .map(|l| Linear {
                weight: Param::from_tensor(Tensor::from_data(
                    TensorData::new(l.weight, [l.inputs, l.outputs]),
                    device,
                )),
                bias: Some(Param::from_tensor(Tensor::from_data(
                    TensorData::new(l.bias, [l.outputs]),
                    device,
                ))),
            })
            .collect();
        let output = linears.pop().expect("checked above: at least two layers");
        Ok(Self {
            hidden: linears,
            output,
            activation,
        })
    }

    pub fn activation(&self) -> Activation {
        self.activation
    }

    /// Inputs and outputs of the network.
    pub fn shape(&self) -> NetworkShape {
        let first = self.hidden.first().unwrap_or(&self.output);
        NetworkShape {
            inputs: first.weight.dims()[0],
            outputs: self.output.weight.dims()[1],
        }
    }

    pub fn spec(&self) -> MlpSpec {
        MlpSpec {
            units: self.output.weight.dims()[0],
            layers: self.hidden.len(),
            activation: self.activation,
        }
    }

    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let mut x = x;
        for layer in &self.hidden {
            x = layer.forward(x);
            x = match self.activation {
                Activation::Relu => relu(x),
                Activation::Softplus => softplus(x, 1.0),
            };
        }
        tanh(self.output.forward(x))
    }

    /// Forward pass over row-major `inputs` ([`Mlp::shape`]'s inputs per row) in chunks, on
    /// the model's own device.
    pub fn predict(&self, inputs: &[f32]) -> Vec<f32> {
        const CHUNK_ROWS: usize = 16_384;
        let device = self.output.weight.val().device();
        let NetworkShape { inputs: n, outputs } = self.shape();
        let mut out = Vec::with_capacity(inputs.len() / n * outputs);
        for chunk in inputs.chunks(CHUNK_ROWS * n) {
            let x = Tensor::from_data(
                TensorData::new(chunk.to_vec(), [chunk.len() / n, n]),
                &device,
            );
            let y = self.forward(x).into_data();
            out.extend(y.iter::<f32>());
        }
        out
    }

    /// The weights as plain data, input layer first.
    pub fn layers(&self) -> Vec<DenseLayer> {
        self.hidden
            .iter()
            .chain(std::iter::once(&self.output))
            .map(|l| {
                let [inputs, outputs] = l.weight.dims();
                DenseLayer {
                    inputs,
                    outputs,
                    weight: l.weight.val().into_data().iter::<f32>().collect(),
                    bias: match &l.bias {
                        Some(b) => b.val().into_data().iter::<f32>().collect(),
                        None => vec![0.0; outputs],
                    },
                }
            })
            .collect()
    }
}

/// The quadcopter's network shape (5 states in, 2 controls out), for the unit tests.
#[cfg(test)]
pub(crate) const QUADCOPTER: NetworkShape = NetworkShape {
    inputs: 5,
    outputs: 2,
};

/// Uniform in [0, 1) from the top 53 bits.
fn unit_interval(rng: &mut impl RngCore) -> f64 {
    (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn xavier_uniform_bounds_zero_bias_and_shapes() {
        let spec = MlpSpec {
            units: 64,
            layers: 2,
            activation: Activation::Relu,
        };
        let mlp = Mlp::init(&spec, QUADCOPTER, 3, &Device::flex()).unwrap();
        let layers = mlp.layers();
        assert_eq!(layers.len(), 3);
        assert_eq!(spec.parameters(QUADCOPTER), 6 * 64 + 65 * 64 + 65 * 2);
        for l in &layers {
            let limit = (6.0 / (l.inputs + l.outputs) as f32).sqrt();
            assert!(l.weight.iter().all(|w| w.abs() <= limit));
            let max = l.weight.iter().fold(0.0f32, |m, w| m.max(w.abs()));
            assert!(
                max > 0.9 * limit,
                "{max} vs {limit}: not spread over the range"
            );
            assert!(l.bias.iter().all(|b| *b == 0.0));
        }
        assert_eq!(mlp.spec(), spec);
        let again = Mlp::init(&spec, QUADCOPTER, 3, &Device::flex()).unwrap();
        assert_eq!(again.layers(), layers);
        assert_ne!(
            Mlp::init(&spec, QUADCOPTER, 4, &Device::flex())
                .unwrap()
                .layers(),
            layers
        );
    }

    #[test]
    fn outputs_are_bounded_by_tanh_for_both_activations() {
        for activation in [Activation::Relu, Activation::Softplus] {
            let spec = MlpSpec {
                units: 16,
                layers: 3,
                activation,
            };
            let mlp = Mlp::init(&spec, QUADCOPTER, 1, &Device::flex()).unwrap();
            let inputs: Vec<f32> = (0..500).map(|i| (i as f32 * 0.37).sin() * 50.0).collect();
            let out = mlp.predict(&inputs);
            assert_eq!(out.len(), 200);
            assert!(out.iter().all(|v| v.abs() <= 1.0 && v.is_finite()));
        }
    }

    #[test]
    fn bad_specs_and_layers_are_refused() {
        assert!("tanh".parse::<Activation>().is_err());
        let spec = MlpSpec {
            units: 0,
            layers: 2,
            activation: Activation::Relu,
        };
        assert!(
            Mlp::init(&spec, QUADCOPTER, 0, &Device::flex())
                .unwrap_err()
                .to_string()
                .contains("units")
        );
        let wrong = vec![DenseLayer {
            inputs: QUADCOPTER.inputs,
            outputs: QUADCOPTER.outputs,
            weight: vec![0.0; 3],
            bias: vec![0.0; QUADCOPTER.outputs],
        }];
        assert!(Mlp::from_layers(wrong, Activation::Relu, &Device::flex()).is_err());
    }
}
