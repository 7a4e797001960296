//! wgpu device bring-up: enumerate adapters, pick one (best by default, or as the user asks), open it.
//!
//! The choice can be forced with `--device` on the command line or the `DELTAVLA_DEVICE` environment variable;
//! `WGPU_BACKEND` (wgpu's own variable, e.g. `vulkan` or `gl`) narrows the backends that are searched.

use crate::error::{KernelError, Result};

/// Environment variable that overrides the adapter choice (same syntax as `--device`).
pub const DEVICE_ENV: &str = "DELTAVLA_DEVICE";

/// Which adapter to open.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DeviceSelector {
    /// The best adapter: discrete GPU, then integrated, virtual, other, and software (CPU) last.
    Auto,
    /// A software adapter (lavapipe/llvmpipe): what CI uses.
    Cpu,
    /// Any hardware adapter; an error when only software adapters exist.
    Gpu,
    /// The N-th adapter in the order `prep devices` lists them.
    Index(usize),
    /// The first adapter whose name contains this text (case-insensitive).
    NameContains(String),
}

impl DeviceSelector {
    pub fn parse(text: &str) -> Result<Self> {
        let trimmed = text.trim();
        match trimmed.to_ascii_lowercase().as_str() {
            "" => Err(KernelError::BadSelector(text.to_string())),
            "auto" => Ok(DeviceSelector::Auto),
            "cpu" => Ok(DeviceSelector::Cpu),
            "gpu" => Ok(DeviceSelector::Gpu),
            lower => match lower.strip_prefix('#') {
                Some(digits) => digits
                    .parse()
                    .map(DeviceSelector::Index)
                    .map_err(|_| KernelError::BadSelector(text.to_string())),
                None => Ok(DeviceSelector::NameContains(lower.to_string())),
            },
        }
    }

    /// The selector given on the command line, else the one in `DELTAVLA_DEVICE`, else `Auto`.
    pub fn from_flag_or_env(flag: Option<&str>) -> Result<Self> {
        match flag {
            Some(text) => Self::parse(text),
            None => match std::env::var(DEVICE_ENV) {
                Ok(text) if !text.trim().is_empty() => Self::parse(&text),
                _ => Ok(DeviceSelector::Auto),
            },
        }
    }
}

impl std::fmt::Display for DeviceSelector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceSelector::Auto => write!(f, "auto"),
            DeviceSelector::Cpu => write!(f, "cpu"),
            DeviceSelector::Gpu => write!(f, "gpu"),
            DeviceSelector::Index(index) => write!(f, "#{index}"),
            DeviceSelector::NameContains(text) => write!(f, "{text}"),
        }
    }
}

/// Where to search for adapters and which one to take.
#[derive(Debug, Clone)]
pub struct DeviceOptions {
    pub selector: DeviceSelector,
    /// Backends to search; `None` means what this build supports, narrowed by `WGPU_BACKEND` when set.
    pub backends: Option<wgpu::Backends>,
}

impl Default for DeviceOptions {
    fn default() -> Self {
        DeviceOptions {
            selector: DeviceSelector::Auto,
            backends: None,
        }
    }
}

/// One adapter as found on this machine.
#[derive(Debug, Clone)]
pub struct AdapterSummary {
    pub index: usize,
    pub name: String,
    pub backend: wgpu::Backend,
    pub device_type: wgpu::DeviceType,
    pub driver: String,
    pub capabilities: crate::capabilities::ShaderCapabilities,
}

impl std::fmt::Display for AdapterSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "#{} {} ({:?}, {:?}{})",
            self.index,
            self.name,
            self.backend,
            self.device_type,
            if self.driver.is_empty() {
                String::new()
            } else {
                format!(", driver {}", self.driver)
            }
        )
    }
}

/// An opened wgpu device with the facts kernels need to size their work.
pub struct GpuDevice {
    /// The instance and adapter the device came from, kept so Burn can be handed the same setup.
    instance: wgpu::Instance,
    wgpu_adapter: wgpu::Adapter,
    /// Burn's device on this same wgpu device and queue, registered on first use (see [`Self::burn_device`]).
    burn: std::sync::Mutex<Option<burn::tensor::Device>>,
    pub device: wgpu::Device,
    /// Compiled kernels by name, so each WGSL module is compiled once per device.
    pub(crate) kernels: std::sync::Mutex<
        std::collections::HashMap<String, std::sync::Arc<crate::harness::ComputeKernel>>,
    >,
    pub queue: wgpu::Queue,
    pub adapter: AdapterSummary,
    pub limits: wgpu::Limits,
    pub features: wgpu::Features,
}

impl std::fmt::Debug for GpuDevice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuDevice")
            .field("adapter", &self.adapter)
            .finish()
    }
}

/// Backends to search, in rounds: an explicit choice or `WGPU_BACKEND` alone. Otherwise `#<index>` and name
/// selectors search everything at once (so indices match `prep devices`), while auto/cpu/gpu try the native
/// APIs first and GL only when those find nothing: GL adapters lack f16 and subgroups, and initialising EGL
/// for nothing makes the loader print noise.
fn backend_rounds(options: &DeviceOptions) -> Vec<wgpu::Backends> {
    let all = wgpu::Backends::PRIMARY | wgpu::Backends::GL;
    match options.backends.or_else(wgpu::Backends::from_env) {
        Some(backends) => vec![backends],
        None => match options.selector {
            DeviceSelector::Index(_) | DeviceSelector::NameContains(_) => vec![all],
            _ => vec![wgpu::Backends::PRIMARY, wgpu::Backends::GL],
        },
    }
}

fn new_instance(backends: wgpu::Backends) -> wgpu::Instance {
    let mut descriptor = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    descriptor.backends = backends;
    wgpu::Instance::new(descriptor)
}

fn summarise(index: usize, adapter: &wgpu::Adapter) -> AdapterSummary {
    let info = adapter.get_info();
    AdapterSummary {
        index,
        name: info.name,
        backend: info.backend,
        device_type: info.device_type,
        driver: info.driver_info,
        capabilities: crate::capabilities::ShaderCapabilities::of(adapter),
    }
}

/// Lower is better. Vulkan is preferred over GL for the same kind of device (GL lacks f16 and subgroups).
fn preference(summary: &AdapterSummary) -> (u8, u8) {
    let kind = match summary.device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    };
    let backend = match summary.backend {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
        _ => 1,
    };
    (kind, backend)
}

type Candidates = Vec<(AdapterSummary, wgpu::Adapter)>;

fn enumerate_backends(backends: wgpu::Backends) -> (wgpu::Instance, Candidates) {
    let instance = new_instance(backends);
    let adapters = pollster::block_on(instance.enumerate_adapters(backends))
        .into_iter()
        .enumerate()
        .map(|(index, adapter)| (summarise(index, &adapter), adapter))
        .collect();
    (instance, adapters)
}

/// The adapters (and their instance) of the first backend round that finds any, and a description of what
/// was searched.
fn enumerate(options: &DeviceOptions) -> (String, Option<(wgpu::Instance, Candidates)>) {
    let rounds = backend_rounds(options);
    let searched = rounds
        .iter()
        .map(|b| format!("{b:?}"))
        .collect::<Vec<_>>()
        .join(", then ");
    for backends in rounds {
        let (instance, adapters) = enumerate_backends(backends);
        if !adapters.is_empty() {
            return (searched, Some((instance, adapters)));
        }
    }
    (searched, None)
}

/// Every adapter wgpu can see (all backends of this build, or those of the options / `WGPU_BACKEND`), numbered
/// as `#<index>` selectors use them.
pub fn list_adapters(options: &DeviceOptions) -> Vec<AdapterSummary> {
    let backends = options
        .backends
        .or_else(wgpu::Backends::from_env)
        .unwrap_or(wgpu::Backends::PRIMARY | wgpu::Backends::GL);
    enumerate_backends(backends)
        .1
        .into_iter()
        .map(|(summary, _)| summary)
        .collect()
}

fn choose(
    selector: &DeviceSelector,
    candidates: Vec<(AdapterSummary, wgpu::Adapter)>,
) -> std::result::Result<(AdapterSummary, wgpu::Adapter), Vec<AdapterSummary>> {
    let available: Vec<AdapterSummary> = candidates.iter().map(|(s, _)| s.clone()).collect();
    let mut matching: Vec<(AdapterSummary, wgpu::Adapter)> = candidates
        .into_iter()
        .filter(|(summary, _)| match selector {
            DeviceSelector::Auto => true,
            DeviceSelector::Cpu => summary.device_type == wgpu::DeviceType::Cpu,
            DeviceSelector::Gpu => summary.device_type != wgpu::DeviceType::Cpu,
            DeviceSelector::Index(index) => summary.index == *index,
            DeviceSelector::NameContains(text) => {
                summary.name.to_ascii_lowercase().contains(text.as_str())
            }
        })
        .collect();
    // A stable sort keeps wgpu's enumeration order among equally good adapters.
    matching.sort_by_key(|(summary, _)| preference(summary));
    matching.into_iter().next().ok_or(available)
}

impl GpuDevice {
    /// Opens the adapter the options ask for, with that adapter's full limits.
    pub fn open(options: &DeviceOptions) -> Result<GpuDevice> {
        let (backends, found) = enumerate(options);
        let Some((instance, candidates)) = found else {
            return Err(KernelError::NoAdapter { backends });
        };
        let (summary, adapter) = choose(&options.selector, candidates).map_err(|available| {
            KernelError::NoMatchingAdapter {
                selector: options.selector.to_string(),
                available: available
                    .iter()
                    .map(|a| a.to_string())
                    .collect::<Vec<_>>()
                    .join("; "),
            }
        })?;
        // Ask for the adapter's own limits: the defaults cap storage buffers far below what lavapipe and real
        // GPUs allow. Every feature the adapter has is enabled (bar the experimental ones and mappable primary
        // buffers), as Burn's runtime does when it opens a device itself: Burn reads the adapter's features
        // to decide which types its kernels use, and it runs on this same device (`burn_device`). Our
        // kernels check `features` (f16, subgroups) before using them.
        let limits = adapter.limits();
        let wanted = wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP;
        let features = adapter.features() & wanted;
        let enabled = adapter.features()
            - wgpu::Features::MAPPABLE_PRIMARY_BUFFERS
            - wgpu::Features::all_experimental_mask();
        let descriptor = wgpu::DeviceDescriptor {
            label: Some("deltavla"),
            required_features: enabled,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        };
        let (device, queue) =
            pollster::block_on(adapter.request_device(&descriptor)).map_err(|err| {
                KernelError::DeviceRequest {
                    adapter: summary.to_string(),
                    reason: err.to_string(),
                }
            })?;
        Ok(GpuDevice {
            instance,
            wgpu_adapter: adapter,
            burn: Default::default(),
            device,
            kernels: Default::default(),
            queue,
            adapter: summary,
            limits,
            features,
        })
    }

    /// Largest buffer a single binding may hold on this device.
    pub fn max_binding_bytes(&self) -> u64 {
        self.limits
            .max_storage_buffer_binding_size
            .min(self.limits.max_buffer_size)
    }

    /// Burn's wgpu device on this adapter, sharing our wgpu device and queue (Burn 0.22 accepts an existing
    /// setup), so label models run on the adapter `--device` chose and tensors can stay on it between our
    /// kernels and the models. Registered with Burn once per `GpuDevice`; later calls return the same device.
    pub fn burn_device(&self) -> Result<burn::tensor::Device> {
        let mut slot = self
            .burn
            .lock()
            .map_err(|_| KernelError::BurnDevice("the Burn device lock was poisoned".into()))?;
        if let Some(device) = slot.as_ref() {
            return Ok(device.clone());
        }
        let setup = burn::tensor::wgpu::WgpuSetup {
            instance: self.instance.clone(),
            adapter: self.wgpu_adapter.clone(),
            device: self.device.clone(),
            queue: self.queue.clone(),
            backend: self.adapter.backend,
        };
        let device = burn::tensor::Device::wgpu_options()
            .setup(setup)
            .init()
            .map_err(|e| KernelError::BurnDevice(format!("{}: {e}", self.adapter)))?;
        *slot = Some(device.clone());
        Ok(device)
    }

    /// Whether this is a software adapter (lavapipe/llvmpipe): correct, but far slower than Burn's CPU backend.
    pub fn is_software(&self) -> bool {
        self.adapter.device_type == wgpu::DeviceType::Cpu
    }

    /// One line for logs and test output: which adapter ran the work.
    pub fn describe(&self) -> String {
        self.adapter.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn selectors_parse() {
        assert_eq!(
            DeviceSelector::parse("auto").ok(),
            Some(DeviceSelector::Auto)
        );
        assert_eq!(
            DeviceSelector::parse(" CPU ").ok(),
            Some(DeviceSelector::Cpu)
        );
        assert_eq!(
            DeviceSelector::parse("#2").ok(),
            Some(DeviceSelector::Index(2))
        );
        assert_eq!(
            DeviceSelector::parse("LLVMpipe").ok(),
            Some(DeviceSelector::NameContains("llvmpipe".into()))
        );
        assert!(matches!(
            DeviceSelector::parse("#x"),
            Err(KernelError::BadSelector(_))
        ));
        assert!(matches!(
            DeviceSelector::parse("  "),
            Err(KernelError::BadSelector(_))
        ));
    }

    #[test]
    fn no_adapter_is_an_error_that_says_how_to_get_one() {
        // Metal does not exist on Linux, so this search finds nothing: the error, not a panic, must result.
        let options = DeviceOptions {
            selector: DeviceSelector::Auto,
            backends: Some(wgpu::Backends::METAL),
        };
        let err = GpuDevice::open(&options).expect_err("no Metal adapter can exist here");
        let message = err.to_string();
        assert!(matches!(err, KernelError::NoAdapter { .. }), "{message}");
        assert!(message.contains("mesa-vulkan-drivers"), "{message}");
    }
}
