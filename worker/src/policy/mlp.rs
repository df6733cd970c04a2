//! A network's shape and its weights as plain data: what the model files hold, without
//! burn (`trainer::mlp` builds the burn module from them; `fleet_types::mlp::MlpSpec` is the
//! cell that asks for one).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::WorkerError;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "utoipa", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    Relu,
    Softplus,
}

impl fmt::Display for Activation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Relu => "relu",
            Self::Softplus => "softplus",
        })
    }
}

impl FromStr for Activation {
    type Err = WorkerError;

    fn from_str(s: &str) -> Result<Self, WorkerError> {
        match s {
            "relu" => Ok(Self::Relu),
            "softplus" => Ok(Self::Softplus),
            other => Err(WorkerError::invalid(
                "activation",
                format!("`{other}` is not one of relu, softplus"),
            )),
        }
    }
}

/// The widths a problem gives a network: its inputs (the state, and the goal where goals are
/// sampled) and its outputs (the controls).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct NetworkShape {
    pub inputs: usize,
    pub outputs: usize,
}

impl NetworkShape {
    /// The widths of every layer, input to output, of `layers` hidden layers of `units`.
    pub fn widths(self, units: usize, layers: usize) -> Vec<usize> {
        let mut widths = vec![self.inputs];
        widths.extend(std::iter::repeat_n(units, layers));
        widths.push(self.outputs);
        widths
    }
}

/// Weights of one dense layer as plain row-major data: `weight` is `[inputs, outputs]`
/// (`y = x W + b`).
#[derive(Clone, Debug, PartialEq)]
pub struct DenseLayer {
    pub inputs: usize,
    pub outputs: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

impl DenseLayer {
    /// Checks that `layers` chain from `shape`'s inputs through at least one hidden layer to
    /// its outputs, each with as many weights and biases as its shape says.
    pub fn check_chain(layers: &[DenseLayer], shape: NetworkShape) -> Result<(), WorkerError> {
        let mut previous = shape.inputs;
        for (i, l) in layers.iter().enumerate() {
            if l.inputs != previous
                || l.weight.len() != l.inputs * l.outputs
                || l.bias.len() != l.outputs
            {
                return Err(WorkerError::invalid(
                    "layers",
                    format!(
                        "layer {i}: {}×{} weight with {} values and {} biases does not follow a {previous}-wide layer",
                        l.inputs,
                        l.outputs,
                        l.weight.len(),
                        l.bias.len()
                    ),
                ));
            }
            previous = l.outputs;
        }
        if layers.len() < 2 || previous != shape.outputs {
            return Err(WorkerError::invalid(
                "layers",
                format!(
                    "need at least one hidden layer and {} outputs",
                    shape.outputs
                ),
            ));
        }
        Ok(())
    }

    /// The shape of a chain: the first layer's inputs and the last one's outputs (not
    /// checked: [`DenseLayer::check_chain`] does that).
    pub fn shape_of(layers: &[DenseLayer]) -> NetworkShape {
        NetworkShape {
            inputs: layers.first().map_or(0, |l| l.inputs),
            outputs: layers.last().map_or(0, |l| l.outputs),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The quadcopter's network: 5 states in, 2 controls out.
    const INPUTS: usize = 5;
    const OUTPUTS: usize = 2;
    const SHAPE: NetworkShape = NetworkShape {
        inputs: INPUTS,
        outputs: OUTPUTS,
    };

    #[test]
    fn a_layer_chain_that_breaks_is_refused_naming_the_layer() {
        let dense = |inputs: usize, outputs: usize| DenseLayer {
            inputs,
            outputs,
            weight: vec![0.0; inputs * outputs],
            bias: vec![0.0; outputs],
        };
        assert!(DenseLayer::check_chain(&[dense(INPUTS, 8), dense(8, OUTPUTS)], SHAPE).is_ok());
        let broken = DenseLayer::check_chain(&[dense(INPUTS, 8), dense(7, OUTPUTS)], SHAPE);
        assert!(format!("{}", broken.unwrap_err()).contains("layer 1: 7×2"));
        let mut short_bias = dense(8, OUTPUTS);
        short_bias.bias.pop();
        assert!(DenseLayer::check_chain(&[dense(INPUTS, 8), short_bias], SHAPE).is_err());
        let no_hidden = DenseLayer::check_chain(&[dense(INPUTS, OUTPUTS)], SHAPE);
        assert!(format!("{}", no_hidden.unwrap_err()).contains("hidden layer"));
        // The cart-pole with goals: 4 + 4 inputs, 1 output; a 5-input chain does not fit it.
        let cartpole = NetworkShape {
            inputs: 8,
            outputs: 1,
        };
        assert!(DenseLayer::check_chain(&[dense(8, 8), dense(8, 1)], cartpole).is_ok());
        assert!(DenseLayer::check_chain(&[dense(INPUTS, 8), dense(8, 1)], cartpole).is_err());
    }
}
