//! A small harness for our own WGSL compute kernels: compile a module, create buffers, dispatch, read back.
//!
//! Every kernel in this crate goes through it, so validation errors surface as `KernelError`s (not panics from
//! wgpu's default error handler) and every dispatch respects the 65,535-workgroups-per-dimension limit.

use std::sync::Arc;

use wgpu::util::DeviceExt;

use crate::device::GpuDevice;
use crate::error::{KernelError, Result};

/// How a kernel sees one of its bindings; binding numbers follow the order of the slice given to `new`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    Uniform,
    ReadOnly,
    ReadWrite,
}

/// A compiled compute pipeline and the layout of its bind group 0.
pub struct ComputeKernel {
    name: String,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    bindings: Vec<Access>,
}

fn pop_scope(scope: wgpu::ErrorScopeGuard) -> Option<String> {
    pollster::block_on(scope.pop()).map(|err| err.to_string())
}

impl ComputeKernel {
    /// Compiles `source` and builds a pipeline for `entry_point` with the given bindings in group 0.
    pub fn new(
        gpu: &GpuDevice,
        name: &str,
        source: &str,
        entry_point: &str,
        bindings: &[Access],
    ) -> Result<Self> {
        let scope = gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = gpu
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(name),
                source: wgpu::ShaderSource::Wgsl(source.into()),
            });
        let entries: Vec<wgpu::BindGroupLayoutEntry> = bindings
            .iter()
            .enumerate()
            .map(|(index, access)| wgpu::BindGroupLayoutEntry {
                binding: index as u32,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: match access {
                        Access::Uniform => wgpu::BufferBindingType::Uniform,
                        Access::ReadOnly => wgpu::BufferBindingType::Storage { read_only: true },
                        Access::ReadWrite => wgpu::BufferBindingType::Storage { read_only: false },
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            })
            .collect();
        let layout = gpu
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some(name),
                entries: &entries,
            });
        let pipeline_layout = gpu
            .device
            .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(name),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            });
        let pipeline = gpu
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(name),
                layout: Some(&pipeline_layout),
                module: &module,
                entry_point: Some(entry_point),
                compilation_options: wgpu::PipelineCompilationOptions::default(),
                cache: None,
            });
        if let Some(reason) = pop_scope(scope) {
            return Err(KernelError::ShaderCompile {
                kernel: name.to_string(),
                reason,
            });
        }
        Ok(ComputeKernel {
            name: name.to_string(),
            pipeline,
            layout,
            bindings: bindings.to_vec(),
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// Records one dispatch of this kernel into `encoder`.
    pub fn record(
        &self,
        gpu: &GpuDevice,
        encoder: &mut wgpu::CommandEncoder,
        buffers: &[&wgpu::Buffer],
        grid: DispatchGrid,
    ) -> Result<()> {
        if buffers.len() != self.bindings.len() {
            return Err(KernelError::Dispatch {
                kernel: self.name.clone(),
                reason: format!(
                    "{} buffers bound, the kernel declares {}",
                    buffers.len(),
                    self.bindings.len()
                ),
            });
        }
        let entries: Vec<wgpu::BindGroupEntry> = buffers
            .iter()
            .enumerate()
            .map(|(index, buffer)| wgpu::BindGroupEntry {
                binding: index as u32,
                resource: buffer.as_entire_binding(),
            })
            .collect();
        let bind_group = gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(&self.name),
            layout: &self.layout,
            entries: &entries,
        });
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(&self.name),
            timestamp_writes: None,
        });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &bind_group, &[]);
        pass.dispatch_workgroups(grid.x, grid.y, 1);
        Ok(())
    }

    /// Dispatches this kernel once and submits the work (without waiting for it).
    pub fn dispatch(
        &self,
        gpu: &GpuDevice,
        buffers: &[&wgpu::Buffer],
        grid: DispatchGrid,
    ) -> Result<()> {
        let mut batch = CommandBatch::new(gpu, &self.name);
        batch.record(self, buffers, grid)?;
        batch.submit()
    }
}

/// Several dispatches recorded into one command buffer and submitted together, with errors captured.
pub struct CommandBatch<'a> {
    gpu: &'a GpuDevice,
    label: String,
    encoder: wgpu::CommandEncoder,
    scope: Option<wgpu::ErrorScopeGuard>,
}

impl<'a> CommandBatch<'a> {
    pub fn new(gpu: &'a GpuDevice, label: &str) -> Self {
        let scope = gpu.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let encoder = gpu
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) });
        CommandBatch {
            gpu,
            label: label.to_string(),
            encoder,
            scope: Some(scope),
        }
    }

    pub fn record(
        &mut self,
        kernel: &ComputeKernel,
        buffers: &[&wgpu::Buffer],
        grid: DispatchGrid,
    ) -> Result<()> {
        kernel.record(self.gpu, &mut self.encoder, buffers, grid)
    }

    /// Submits everything recorded; a validation error anywhere in the batch becomes `KernelError::Dispatch`.
    pub fn submit(mut self) -> Result<()> {
        let encoder = std::mem::replace(
            &mut self.encoder,
            self.gpu
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor::default()),
        );
        self.gpu.queue.submit([encoder.finish()]);
        match self.scope.take().and_then(pop_scope) {
            Some(reason) => Err(KernelError::Dispatch {
                kernel: self.label.clone(),
                reason,
            }),
            None => Ok(()),
        }
    }
}

impl Drop for CommandBatch<'_> {
    fn drop(&mut self) {
        // An unsubmitted batch still owns its error scope; close it so scopes stay balanced.
        if let Some(scope) = self.scope.take() {
            let _ = pop_scope(scope);
        }
    }
}

/// A dispatch of `x * y` workgroups that covers `items` invocations of a 1-D problem.
///
/// wgpu allows at most `max_compute_workgroups_per_dimension` (65,535 on every adapter we know) workgroups per
/// dimension, so large problems spill over into y. A kernel recovers its item as
/// `gid.x + gid.y * row_items` and returns when that is `>= items`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DispatchGrid {
    pub x: u32,
    pub y: u32,
    /// Invocations in one row of the grid (`x * workgroup_size`): the stride of `gid.y`.
    pub row_items: u32,
}

impl DispatchGrid {
    pub fn for_items(
        gpu: &GpuDevice,
        kernel: &str,
        items: u64,
        workgroup_size: u32,
    ) -> Result<Self> {
        Self::for_items_with_limit(
            kernel,
            items,
            workgroup_size,
            gpu.limits.max_compute_workgroups_per_dimension,
        )
    }

    pub fn for_items_with_limit(
        kernel: &str,
        items: u64,
        workgroup_size: u32,
        max_per_dim: u32,
    ) -> Result<Self> {
        if items == 0 || workgroup_size == 0 || max_per_dim == 0 {
            return Err(KernelError::invalid(
                kernel,
                "nothing to dispatch (zero items)",
            ));
        }
        let groups = items.div_ceil(u64::from(workgroup_size));
        let x = groups.min(u64::from(max_per_dim));
        let y = groups.div_ceil(x);
        if y > u64::from(max_per_dim) || x * u64::from(workgroup_size) > u64::from(u32::MAX) {
            return Err(KernelError::invalid(
                kernel,
                format!("{items} items need more than {max_per_dim}² workgroups; split the batch"),
            ));
        }
        Ok(DispatchGrid {
            x: x as u32,
            y: y as u32,
            row_items: (x * u64::from(workgroup_size)) as u32,
        })
    }
}

/// Buffers are never created empty (wgpu rejects zero-sized bindings); kernels know their real lengths.
fn padded(bytes: &[u8]) -> std::borrow::Cow<'_, [u8]> {
    if bytes.len().is_multiple_of(4) && !bytes.is_empty() {
        std::borrow::Cow::Borrowed(bytes)
    } else {
        let mut owned = bytes.to_vec();
        owned.resize(bytes.len().div_ceil(4).max(1) * 4, 0);
        std::borrow::Cow::Owned(owned)
    }
}

impl GpuDevice {
    /// The kernel compiled from `source` for `entry_point`, compiled on first use and cached under `name`.
    pub fn kernel(
        &self,
        name: &str,
        source: &str,
        entry_point: &str,
        bindings: &[Access],
    ) -> Result<Arc<ComputeKernel>> {
        let mut cache = self
            .kernels
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some(kernel) = cache.get(name) {
            return Ok(Arc::clone(kernel));
        }
        let kernel = Arc::new(ComputeKernel::new(
            self,
            name,
            source,
            entry_point,
            bindings,
        )?);
        cache.insert(name.to_string(), Arc::clone(&kernel));
        Ok(kernel)
    }

    /// A read-only storage buffer holding `data` (padded to a multiple of 4 bytes).
    pub fn storage_from<T: bytemuck::Pod>(&self, label: &str, data: &[T]) -> wgpu::Buffer {
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: &padded(bytemuck::cast_slice(data)),
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            })
    }

    /// A storage buffer holding `data` that kernels may also write (bound read-write).
    pub fn storage_from_writable<T: bytemuck::Pod>(&self, label: &str, data: &[T]) -> wgpu::Buffer {
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: &padded(bytemuck::cast_slice(data)),
                usage: wgpu::BufferUsages::STORAGE
                    | wgpu::BufferUsages::COPY_SRC
                    | wgpu::BufferUsages::COPY_DST,
            })
    }

    /// A zeroed storage buffer the kernel writes and the host reads back.
    pub fn storage_output(&self, label: &str, bytes: u64) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.div_ceil(4).max(1) * 4,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// A uniform buffer holding one parameter block.
    pub fn uniform_from<T: bytemuck::Pod>(&self, label: &str, value: &T) -> wgpu::Buffer {
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: &padded(bytemuck::bytes_of(value)),
                usage: wgpu::BufferUsages::UNIFORM,
            })
    }

    /// Copies the first `count` elements of `buffer` back to the host, waiting for all submitted work.
    pub fn read_back<T: bytemuck::Pod>(
        &self,
        kernel: &str,
        buffer: &wgpu::Buffer,
        count: usize,
    ) -> Result<Vec<T>> {
        let bytes = (count * std::mem::size_of::<T>()) as u64;
        if bytes == 0 {
            return Ok(Vec::new());
        }
        let copy_bytes = bytes.div_ceil(4) * 4;
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("read-back"),
            size: copy_bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("read-back"),
            });
        encoder.copy_buffer_to_buffer(buffer, 0, &staging, 0, Some(copy_bytes));
        self.queue.submit([encoder.finish()]);
        let slice = staging.slice(..);
        let (sender, receiver) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |outcome| {
            let _ = sender.send(outcome);
        });
        let failed = |reason: String| KernelError::Dispatch {
            kernel: kernel.to_string(),
            reason,
        };
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|err| failed(err.to_string()))?;
        receiver
            .recv()
            .map_err(|err| failed(err.to_string()))?
            .map_err(|err| failed(err.to_string()))?;
        let mapped = slice
            .get_mapped_range()
            .map_err(|err| failed(err.to_string()))?;
        // pod_collect_to_vec copies, so the mapping's alignment does not matter.
        let out = bytemuck::pod_collect_to_vec::<u8, T>(&mapped[..bytes as usize]);
        drop(mapped);
        staging.unmap();
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_spills_into_y_beyond_the_per_dimension_limit() {
        let grid = DispatchGrid::for_items_with_limit("t", 10_000_000, 64, 65_535).unwrap();
        assert_eq!(grid.x, 65_535);
        assert_eq!(grid.y, 3);
        assert!(u64::from(grid.row_items) * u64::from(grid.y) >= 10_000_000);
        let small = DispatchGrid::for_items_with_limit("t", 100, 64, 65_535).unwrap();
        assert_eq!((small.x, small.y, small.row_items), (2, 1, 128));
        assert!(DispatchGrid::for_items_with_limit("t", 0, 64, 65_535).is_err());
    }
}
