//! Choosing where tensors live.

use tch::Device;

/// What to run on, as a user writes it in a config or on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// CUDA if libtorch sees a GPU, else the CPU.
    #[default]
    Auto,
    Cpu,
    Cuda(usize),
}

impl DeviceChoice {
    /// The device to use; `Cuda` on a machine without a GPU is an error that says so.
    pub fn resolve(self) -> Result<Device, String> {
        match self {
            DeviceChoice::Auto => Ok(Device::cuda_if_available()),
            DeviceChoice::Cpu => Ok(Device::Cpu),
            DeviceChoice::Cuda(i) => {
                let n = tch::Cuda::device_count();
                if (i as i64) < n {
                    Ok(Device::Cuda(i))
                } else {
                    Err(format!(
                        "CUDA device {i} requested but libtorch sees {n} GPU(s); use --device cpu or check the driver"
                    ))
                }
            }
        }
    }
}
