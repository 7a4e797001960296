//! Running our hand-written WGSL on Burn's cubecl wgpu runtime (Burn's `template` feature): a kernel's source
//! is assembled from snippets, `{{name}}` placeholders are filled with compile-time constants (each set of
//! values is its own cached pipeline), its buffers are bound in the order its `@binding`s are numbered (the
//! pipeline layout is derived from the shader, so every declared binding must be used), and tensors are
//! made contiguous f32 at an aligned offset before they are bound.

use burn::backend::wgpu::{
    into_contiguous, CubeTensor, KernelSource, SourceKernel, SourceTemplate,
};
use burn::backend::DType;
use burn::cubecl::client::Client;
use burn::cubecl::prelude::KernelId;
use burn::cubecl::server::{Handle, KernelArguments};
use burn::cubecl::{CubeCount, CubeDim};

/// wgpu's minimum storage-buffer offset alignment on every adapter we target.
const BINDING_ALIGNMENT: u64 = 256;
/// Workgroups per dispatch dimension (WebGPU's default limit, lavapipe's too).
pub const MAX_WORKGROUPS: u32 = 65_535;

/// `wgsl/row_access.wgsl`: vec4 row readers/writers, instantiated per buffer (`BUFFER` → its name).
const ROW_ACCESS: &str = include_str!("wgsl/row_access.wgsl");
/// `wgsl/row_access_vec4.wgsl`: the same for buffers declared `array<ROW>` of vec4s ([`RowIo::vec4`]).
const ROW_ACCESS_VEC4: &str = include_str!("wgsl/row_access_vec4.wgsl");

/// One entry point: `fn main` in the concatenation of `parts`, plus `read4_<b>`/`write4_<b>` for each
/// buffer `b` in `row_buffers`.
#[derive(Debug, Clone, Copy)]
pub struct WgslKernel {
    pub name: &'static str,
    pub parts: &'static [&'static str],
    pub row_buffers: &'static [&'static str],
    pub workgroup: u32,
}

/// Compile-time constants of one launch: `{{name}}` in the source becomes the value.
pub type Constants = Vec<(&'static str, u32)>;

/// The element type of a kernel's "io" buffers, which its source declares as `array<IO>` and converts
/// with `f32(…)` / `IO(…)` (the row readers and writers do): f32, or f16 with f32 arithmetic (the source
/// then starts with `enable f16;`, which needs the adapter's `SHADER_F16`). Each is its own pipeline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum IoElement {
    F32,
    F16,
}

impl IoElement {
    /// The element type of `dtype`, if the kernels take it.
    pub fn of(dtype: DType) -> Option<IoElement> {
        match dtype {
            DType::F32 => Some(IoElement::F32),
            DType::F16 => Some(IoElement::F16),
            _ => None,
        }
    }

    pub fn dtype(self) -> DType {
        match self {
            IoElement::F32 => DType::F32,
            IoElement::F16 => DType::F16,
        }
    }

    fn bytes(self) -> usize {
        match self {
            IoElement::F32 => 4,
            IoElement::F16 => 2,
        }
    }

    /// What the source is prefixed with: the alias `IO`, and the f16 extension where it is used.
    fn prelude(self) -> &'static str {
        match self {
            IoElement::F32 => "alias IO = f32;\n",
            IoElement::F16 => "enable f16;\nalias IO = f16;\n",
        }
    }
}

/// How a kernel's row buffers are declared and read: `array<ROW>` where the prelude makes `ROW` the io type,
/// or, with `vec4`, a vec4 of it. The vec4 form needs every row width and start to be a multiple of 4; it
/// exists for lavapipe, which reads a storage buffer one element of one invocation at a time, so one vec4
/// read costs about what one scalar read does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct RowIo {
    pub element: IoElement,
    pub vec4: bool,
}

impl RowIo {
    fn prelude(self) -> String {
        let row = if self.vec4 { "vec4<IO>" } else { "IO" };
        format!("{}alias ROW = {row};\n", self.element.prelude())
    }

    fn access(self) -> &'static str {
        if self.vec4 {
            ROW_ACCESS_VEC4
        } else {
            ROW_ACCESS
        }
    }
}

struct Source {
    kernel: WgslKernel,
    constants: Constants,
    io: RowIo,
}

impl KernelSource for Source {
    fn source(&self) -> SourceTemplate {
        let template = self
            .kernel
            .parts
            .iter()
            .fold(SourceTemplate::new(self.io.prelude()), |t, part| {
                t.add_template(*part)
            });
        let template = self.kernel.row_buffers.iter().fold(template, |t, buffer| {
            t.add_template(self.io.access().replace("BUFFER", buffer))
        });
        self.constants.iter().fold(template, |t, (name, value)| {
            t.register(*name, value.to_string())
        })
    }

    fn id(&self) -> KernelId {
        KernelId::new::<Self>().info((self.kernel.name, self.constants.clone(), self.io))
    }

    fn lang(&self) -> &'static str {
        "wgsl"
    }
}

/// The WGSL text `kernel` compiles to with `constants` and `io` (for tests that inspect a kernel's source).
#[cfg(test)]
pub(crate) fn source_text(kernel: WgslKernel, constants: Constants, io: RowIo) -> String {
    Source {
        kernel,
        constants,
        io,
    }
    .source()
    .complete()
}

/// Enqueues `kernel` (its placeholders filled from `constants`) over `grid` workgroups with `buffers` bound
/// as @binding(0..).
pub fn launch(
    client: &Client,
    kernel: WgslKernel,
    constants: Constants,
    grid: [u32; 2],
    buffers: &[&Handle],
) {
    launch_with_io(client, kernel, constants, IoElement::F32, grid, buffers);
}

/// [`launch`] with the kernel's io buffers of element type `io`.
pub fn launch_with_io(
    client: &Client,
    kernel: WgslKernel,
    constants: Constants,
    io: IoElement,
    grid: [u32; 2],
    buffers: &[&Handle],
) {
    let io = RowIo {
        element: io,
        vec4: false,
    };
    launch_with_rows(client, kernel, constants, io, grid, buffers);
}

/// [`launch_with_io`] with the row buffers declared and read as `io` says.
pub fn launch_with_rows(
    client: &Client,
    kernel: WgslKernel,
    constants: Constants,
    io: RowIo,
    grid: [u32; 2],
    buffers: &[&Handle],
) {
    let arguments = buffers.iter().fold(KernelArguments::new(), |args, handle| {
        args.with_buffer((*handle).clone().binding())
    });
    client.launch(
        Box::new(SourceKernel::new(
            Source {
                kernel,
                constants,
                io,
            },
            CubeDim::new_1d(kernel.workgroup),
        )),
        CubeCount::Static(grid[0], grid[1], 1),
        arguments,
    );
}

/// A 2-D grid covering `items` invocations of `workgroup` each, and the row stride (`gid.y * row_items`).
pub fn grid_for_items(items: u64, workgroup: u32) -> ([u32; 2], u32) {
    let groups = items.div_ceil(u64::from(workgroup)).max(1);
    let x = groups.min(u64::from(MAX_WORKGROUPS)) as u32;
    let y = groups.div_ceil(u64::from(x)) as u32;
    ([x, y], x * workgroup)
}

/// `tensor` as a kernel can bind it: f32, contiguous, starting at an aligned offset. A contiguous view that
/// starts mid-buffer would be copied; Burn 0.22's slices arrive as fresh buffers (see the attention parity
/// test with views), so that copy is a guard, not a path the trainer takes.
pub fn bindable(tensor: CubeTensor) -> CubeTensor {
    bindable_as(tensor, IoElement::F32)
}

/// [`bindable`] for a tensor of element type `io`.
pub fn bindable_as(tensor: CubeTensor, io: IoElement) -> CubeTensor {
    assert_eq!(
        tensor.dtype,
        io.dtype(),
        "the kernel takes {:?} tensors here, got {:?}",
        io.dtype(),
        tensor.dtype
    );
    let tensor = into_contiguous(tensor);
    if tensor
        .handle
        .offset_start
        .unwrap_or(0)
        .is_multiple_of(BINDING_ALIGNMENT)
    {
        return tensor;
    }
    let bytes = tensor
        .client
        .read_one(tensor.handle.clone())
        .expect("reading a tensor back to realign it");
    let handle = tensor.client.create_from_slice(&bytes);
    CubeTensor::new_contiguous(
        tensor.client.clone(),
        tensor.device.clone(),
        tensor.meta.shape().clone(),
        handle,
        io.dtype(),
    )
}

/// A fresh f32 output tensor of `shape` on `like`'s device.
pub fn empty_f32(like: &CubeTensor, shape: &[usize]) -> CubeTensor {
    empty_as(like, shape, IoElement::F32)
}

/// A fresh output tensor of `shape` and element type `io` on `like`'s device.
pub fn empty_as(like: &CubeTensor, shape: &[usize], io: IoElement) -> CubeTensor {
    let elements: usize = shape.iter().product();
    let handle = like.client.empty(elements * io.bytes());
    CubeTensor::new_contiguous(
        like.client.clone(),
        like.device.clone(),
        burn::tensor::Shape::from(shape.to_vec()),
        handle,
        io.dtype(),
    )
}

/// A small read-only buffer (parameters, masks) uploaded from the host.
pub fn upload<T: bytemuck::Pod>(client: &Client, values: &[T]) -> Handle {
    client.create_from_slice(bytemuck::cast_slice(values))
}
