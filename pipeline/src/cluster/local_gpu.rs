//! One worker per GPU without per-task configuration: a worker given no `--device` (and no
//! `DELTAVLA_DEVICE`) takes the GPU its scheduler assigned it. Vulkan ignores `CUDA_VISIBLE_DEVICES`, so
//! the assignment is read from the environment and mapped onto the hardware adapters wgpu lists.

use deltavla_kernels::{wgpu, AdapterSummary};

/// Where the worker's GPU slot comes from, in order: the first GPU of `CUDA_VISIBLE_DEVICES` (what Slurm's
/// `--gres=gpu` and Kubernetes' device plugins set), Slurm's `SLURM_LOCALID` (the task's rank on its
/// node under `srun`), `LOCAL_RANK` (torchrun and most launchers).
pub const SLOT_VARIABLES: [&str; 3] = ["CUDA_VISIBLE_DEVICES", "SLURM_LOCALID", "LOCAL_RANK"];

/// The slot and the variable that gave it, from `var` (the environment, in use).
pub fn slot_from(var: impl Fn(&str) -> Option<String>) -> Option<(usize, &'static str)> {
    SLOT_VARIABLES.iter().find_map(|&name| {
        let value = var(name)?;
        // CUDA_VISIBLE_DEVICES may list several (the first is this worker's) or name GPUs by UUID,
        // which does not say which Vulkan adapter it is: then the next variable decides.
        let first = value.split(',').next()?.trim().parse().ok()?;
        Some((first, name))
    })
}

/// The adapter (its `#index`) for `slot`: the hardware adapters on the native APIs (Vulkan, Metal, DX12),
/// in the order `prep devices` lists them, taken `slot` modulo their count (a node whose cgroup shows a
/// task only its own GPU lists one). `None` when there is no hardware adapter: the usual choice applies.
pub fn adapter_for(adapters: &[AdapterSummary], slot: usize) -> Option<usize> {
    let hardware: Vec<usize> = adapters
        .iter()
        .filter(|a| a.device_type != wgpu::DeviceType::Cpu)
        .filter(|a| {
            matches!(
                a.backend,
                wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12
            )
        })
        .map(|a| a.index)
        .collect();
    if hardware.is_empty() {
        None
    } else {
        Some(hardware[slot % hardware.len()])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn adapter(index: usize, backend: wgpu::Backend, kind: wgpu::DeviceType) -> AdapterSummary {
        AdapterSummary {
            index,
            name: format!("adapter {index}"),
            backend,
            device_type: kind,
            driver: String::new(),
            capabilities: Default::default(),
        }
    }

    #[test]
    fn each_slot_gets_a_hardware_adapter_on_a_native_api() {
        use wgpu::{Backend::*, DeviceType::*};
        // Two GPUs on Vulkan, the same two again on GL, and lavapipe.
        let listed = [
            adapter(0, Vulkan, DiscreteGpu),
            adapter(1, Vulkan, Cpu),
            adapter(2, Vulkan, DiscreteGpu),
            adapter(3, Gl, DiscreteGpu),
            adapter(4, Gl, DiscreteGpu),
        ];
        assert_eq!(adapter_for(&listed, 0), Some(0));
        assert_eq!(adapter_for(&listed, 1), Some(2));
        assert_eq!(adapter_for(&listed, 2), Some(0), "slots wrap around");
        assert_eq!(adapter_for(&listed[1..2], 3), None, "software only");
    }

    #[test]
    fn the_slot_comes_from_the_first_variable_that_names_one() {
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            move |name: &str| {
                pairs
                    .iter()
                    .find(|(n, _)| *n == name)
                    .map(|(_, v)| v.to_string())
            }
        };
        assert_eq!(
            slot_from(env(&[
                ("CUDA_VISIBLE_DEVICES", "3,4"),
                ("SLURM_LOCALID", "1")
            ])),
            Some((3, "CUDA_VISIBLE_DEVICES"))
        );
        assert_eq!(
            slot_from(env(&[
                ("CUDA_VISIBLE_DEVICES", "GPU-5d1c0e2a"),
                ("SLURM_LOCALID", "1")
            ])),
            Some((1, "SLURM_LOCALID"))
        );
        assert_eq!(
            slot_from(env(&[("LOCAL_RANK", "2")])),
            Some((2, "LOCAL_RANK"))
        );
        assert_eq!(slot_from(env(&[])), None);
    }
}
