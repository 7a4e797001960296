//! Which Burn devices keep their tensors in host memory: there a model's input is best computed by the
//! engine and handed over (reading planes back costs nothing), elsewhere on the device itself, by the
//! preprocessing ops (`resample_op`, `pil_canvas_op`).

use burn::backend::DispatchDevice;
use burn::tensor::Device;

/// Whether `device` keeps its tensors in host memory (Flex).
pub fn is_host_device(device: &Device) -> bool {
    matches!(
        device.clone().inner().as_dispatch(),
        DispatchDevice::Flex(_)
    )
}
