//! Which burn device trains: the pure-Rust `flex` CPU backend by default, `wgpu` (Vulkan on the
//! GPU nodes) when the binary is built with the `wgpu` feature.

use std::fmt;
use std::str::FromStr;

use burn::tensor::Device;

use crate::error::{Result, TrainerError};

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Backend {
    #[default]
    Flex,
    Wgpu,
}

impl Backend {
    pub fn device(self) -> Result<Device> {
        match self {
            Self::Flex => Ok(Device::flex()),
            Self::Wgpu => wgpu_device(),
        }
    }
}

#[cfg(feature = "wgpu")]
fn wgpu_device() -> Result<Device> {
    Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice))
}

#[cfg(not(feature = "wgpu"))]
fn wgpu_device() -> Result<Device> {
    Err(TrainerError::setting(
        "backend",
        "wgpu: this binary was built without it; rebuild with `cargo build --release -p trainer --features wgpu`",
    ))
}

impl FromStr for Backend {
    type Err = TrainerError;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "flex" => Ok(Self::Flex),
            "wgpu" => Ok(Self::Wgpu),
            "cuda" => Err(TrainerError::setting(
                "backend",
                "cuda is not offered: burn's cuda backend downloads LLVM in its build script, which these machines cannot reach; use wgpu on GPU nodes",
            )),
            other => Err(TrainerError::setting(
                "backend",
                format!("`{other}` is not one of flex, wgpu"),
            )),
        }
    }
}

impl fmt::Display for Backend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Flex => "flex",
            Self::Wgpu => "wgpu",
        })
    }
}
