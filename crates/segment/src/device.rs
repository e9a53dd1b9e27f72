//! Where the networks run: the CPU (burn's Flex backend with our own inference operations) or, in a build with the
//! `cuda` feature, an NVIDIA GPU through burn's CUDA backend.
//!
//! On a GPU the networks run on burn's own operations (ours are CPU code: see `nets::layers::is_cpu_inference`),
//! and the CRF-RNN layer copies its inputs to the host, runs the permutohedral lattice there and copies the
//! marginals back (forward and backward alike): the lattice is this crate's CPU code, and a keyframe's CRF-RNN
//! moves 23 × 320 × 240 floats each way, about 7 MB.

use std::fmt;
use std::str::FromStr;

use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::SegmentError;

/// A compute device, written `cpu`, `cuda` (the first GPU; `gpu` is the same) or `cuda:N`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum ComputeDevice {
    /// The CPU, on every core rayon is given.
    #[default]
    Cpu,
    /// The CUDA GPU of this index.
    Cuda(usize),
}

impl ComputeDevice {
    /// Whether this build can run on CUDA GPUs (the `cuda` feature).
    pub const CUDA_BUILT: bool = cfg!(feature = "cuda");

    /// The burn device for inference (add `.autodiff()` for training). A CUDA device in a build without the
    /// `cuda` feature, or one that cannot run a first tensor (no driver, no such GPU), is an error that says so.
    pub fn burn_device(self) -> Result<Device, SegmentError> {
        match self {
            ComputeDevice::Cpu => Ok(Device::flex()),
            ComputeDevice::Cuda(index) => cuda_device(index),
        }
    }
}

/// The GPU, after a one-element round trip: cubecl panics on a missing driver or device at the first operation,
/// which this turns into an error here rather than a panic in the middle of a run. A device that passed is not
/// probed again (training asks twice: once before its data is rendered).
#[cfg(feature = "cuda")]
fn cuda_device(index: usize) -> Result<Device, SegmentError> {
    use std::sync::{Arc, Mutex};
    // One probe at a time (the panic hook is the process's), and the indices that passed.
    static PASSED: Mutex<Vec<usize>> = Mutex::new(Vec::new());
    let mut passed = PASSED.lock().unwrap_or_else(|e| e.into_inner());
    let device = Device::cuda(index);
    if passed.contains(&index) {
        return Ok(device);
    }
    // cubecl runs the device on a thread of its own: the panic that names the cause (no driver, no such GPU)
    // happens there, and this thread sees only a closed channel. The hook keeps the first message of any thread,
    // and prints nothing: the error below says it instead.
    let first_panic: Arc<Mutex<Option<String>>> = Arc::default();
    let hook = std::panic::take_hook();
    let keep = first_panic.clone();
    std::panic::set_hook(Box::new(move |info| {
        let mut first = keep.lock().unwrap_or_else(|e| e.into_inner());
        if first.is_none() {
            let message = info
                .payload()
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| info.payload().downcast_ref::<&str>().map(|s| s.to_string()));
            *first = Some(message.unwrap_or_else(|| info.to_string()));
        }
    }));
    let probe = || burn::tensor::Tensor::<1>::ones([1], &device).into_data();
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(probe));
    std::panic::set_hook(hook);
    match result {
        Ok(_) => {
            passed.push(index);
            Ok(device)
        }
        Err(_) => {
            let reason = first_panic.lock().unwrap_or_else(|e| e.into_inner()).take();
            let reason = reason.unwrap_or_else(|| "unknown failure".into());
            Err(SegmentError::Device(format!("cuda:{index} cannot run: {reason}")))
        }
    }
}

#[cfg(not(feature = "cuda"))]
fn cuda_device(index: usize) -> Result<Device, SegmentError> {
    Err(SegmentError::Device(format!(
        "cuda:{index}: this matfusion was built without GPU support (rebuild with `--features cuda`)"
    )))
}

impl fmt::Display for ComputeDevice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ComputeDevice::Cpu => f.write_str("cpu"),
            ComputeDevice::Cuda(index) => write!(f, "cuda:{index}"),
        }
    }
}

impl FromStr for ComputeDevice {
    type Err = SegmentError;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let bad = || SegmentError::Device(format!("device `{text}`: expected cpu, cuda or cuda:N"));
        match text.trim().to_ascii_lowercase().as_str() {
            "cpu" => Ok(ComputeDevice::Cpu),
            "cuda" | "gpu" => Ok(ComputeDevice::Cuda(0)),
            other => match other.strip_prefix("cuda:") {
                Some(index) => index.parse().map(ComputeDevice::Cuda).map_err(|_| bad()),
                None => Err(bad()),
            },
        }
    }
}

impl TryFrom<String> for ComputeDevice {
    type Error = SegmentError;

    fn try_from(text: String) -> Result<Self, Self::Error> {
        text.parse()
    }
}

impl From<ComputeDevice> for String {
    fn from(device: ComputeDevice) -> String {
        device.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_parse_and_print_as_written() {
        for (text, device) in [
            ("cpu", ComputeDevice::Cpu),
            ("CPU", ComputeDevice::Cpu),
            ("cuda", ComputeDevice::Cuda(0)),
            ("gpu", ComputeDevice::Cuda(0)),
            ("cuda:2", ComputeDevice::Cuda(2)),
        ] {
            assert_eq!(text.parse::<ComputeDevice>().unwrap(), device, "{text}");
        }
        assert_eq!(ComputeDevice::Cuda(1).to_string(), "cuda:1");
        assert_eq!(ComputeDevice::Cuda(1).to_string().parse::<ComputeDevice>().unwrap(), ComputeDevice::Cuda(1));
        for bad in ["", "cuda:", "cuda:-1", "cuda:x", "tpu", "cuda0"] {
            let error = bad.parse::<ComputeDevice>().unwrap_err().to_string();
            assert!(error.contains("expected cpu, cuda or cuda:N"), "{bad}: {error}");
        }
    }

    #[test]
    fn the_cpu_is_always_available_and_a_gpu_only_in_a_cuda_build() {
        assert!(ComputeDevice::Cpu.burn_device().is_ok());
        if !ComputeDevice::CUDA_BUILT {
            let error = ComputeDevice::Cuda(0).burn_device().unwrap_err().to_string();
            assert!(error.contains("--features cuda"), "{error}");
        }
    }

    #[test]
    fn a_device_in_toml_is_its_name() {
        #[derive(Serialize, Deserialize)]
        struct Config {
            device: ComputeDevice,
        }
        let config: Config = toml::from_str("device = \"cuda:1\"").unwrap();
        assert_eq!(config.device, ComputeDevice::Cuda(1));
        assert_eq!(toml::to_string(&config).unwrap().trim(), "device = \"cuda:1\"");
        assert!(toml::from_str::<Config>("device = \"tpu\"").is_err());
    }
}
