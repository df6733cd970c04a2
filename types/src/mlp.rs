//! A network's shape as a sweep asks for it, without burn (`trainer::mlp` builds the burn
//! module from it); the weights and the shape of the files are the worker's
//! ([`worker::policy::mlp`]), which flies them as warm starts.

use std::fmt;

use serde::{Deserialize, Serialize};

pub use worker::policy::mlp::{Activation, DenseLayer, NetworkShape};

use crate::error::{Error, Result};

/// One cell of a sweep grid: `<units>-<layers>` in the paper's tables.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct MlpSpec {
    pub units: usize,
    pub layers: usize,
    pub activation: Activation,
}

impl MlpSpec {
    pub fn validate(&self) -> Result<()> {
        if self.units == 0 {
            return Err(Error::setting("units", "must be at least 1"));
        }
        if self.layers == 0 {
            return Err(Error::setting("layers", "must be at least 1"));
        }
        Ok(())
    }

    /// Widths of every layer, input to output, for a problem's `shape`.
    pub fn widths(&self, shape: NetworkShape) -> Vec<usize> {
        shape.widths(self.units, self.layers)
    }

    pub fn parameters(&self, shape: NetworkShape) -> usize {
        self.widths(shape)
            .windows(2)
            .map(|w| (w[0] + 1) * w[1])
            .sum()
    }
}

impl fmt::Display for MlpSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}-{}-{}", self.units, self.layers, self.activation)
    }
}
