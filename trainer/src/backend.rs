//! Which burn device trains: the pure-Rust `flex` CPU backend by default, `wgpu` (Vulkan on the
//! GPU nodes, or Mesa's software Vulkan, lavapipe, where there is no GPU) when the binary is
//! built with the `wgpu` feature.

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

/// The Vulkan device, brought up once per process (burn's runtime cannot be set up twice).
///
/// Pinned to Vulkan, the API of the GPU nodes and of lavapipe in CI, so that both run the same
/// path and a machine without a Vulkan driver is told so, instead of the device coming up
/// quietly on another API or panicking at the first tensor.
#[cfg(feature = "wgpu")]
fn wgpu_device() -> Result<Device> {
    use burn::tensor::wgpu::WgpuBackend;
    static DEVICE: std::sync::OnceLock<std::result::Result<Device, String>> =
        std::sync::OnceLock::new();
    DEVICE
        .get_or_init(|| {
            Device::wgpu_options()
                .graphics_api(WgpuBackend::Vulkan)
                .init()
                .map_err(|e| e.to_string())
        })
        .clone()
        .map_err(|reason| TrainerError::Device {
            backend: "wgpu",
            reason: format!(
                "{reason} (a Vulkan driver is needed: the GPU's, or Mesa's lavapipe from Debian's mesa-vulkan-drivers)"
            ),
        })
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
