//! The fused masked attention as a Burn op, through Burn's backend-extension API: one trait, implemented by
//! the cubecl backend with our WGSL kernels (`cube_launch.rs`), by Flex with plain Burn ops (`plain_burn.rs`)
//! and by `Autodiff<B, C>` with a hand-written backward (`autodiff.rs`). Callers use [`fused_masked_attention`]
//! on `Tensor<4>` values of any device; it validates the shapes against the layout first.

use std::any::Any;
use std::sync::{Arc, Mutex, PoisonError};

use burn::backend::{backend_extension, tensor::FloatTensor, Backend};
use burn::tensor::{DType, Tensor};

use super::blocking::TileBlocking;
use super::group_mask::{GroupMask, KERNEL, MAX_DIM};
use crate::error::{KernelError, Result};

/// The default bound on the tiles of the other side one wgpu dispatch of the fused attention walks: 256 tiles
/// (4,096 tokens). lavapipe ends all of a shader invocation's loops, silently, once they have run 65,535
/// iterations together (Mesa's `LP_MAX_TGSI_LOOP_ITERATIONS`), and a walk costs about 50–110 of them per
/// tile (README, "Trainer kernels"), so one dispatch over 1,025 tiles (S = 16,384) gave wrong gradients.
/// 256 keeps each dispatch under half the limit; a GPU has no such limit and pays a few more dispatches.
pub const DEFAULT_TILES_PER_DISPATCH: usize = 256;

/// The group layout and softmax scale of one attention, with what the kernels derive from it (tile classes,
/// the permission matrix as u32) computed once. Cheap to clone: models build it once and pass it every step.
#[derive(Debug, Clone)]
pub struct AttentionLayout {
    inner: Arc<LayoutInner>,
}

#[derive(Debug)]
struct LayoutInner {
    mask: GroupMask,
    scale: f32,
    tile_classes: Vec<u32>,
    allowed_u32: Vec<u32>,
    /// How many tiles of the other side (key tiles in the forward, query tiles in the backward) one of the
    /// wgpu kernels' dispatches walks at most ([`AttentionLayout::with_tiles_per_dispatch`]).
    tiles_per_dispatch: usize,
    /// The most workgroup memory one of the wgpu kernels' workgroups may use, in bytes, below the device's
    /// own limit ([`AttentionLayout::with_workgroup_memory`]); `None`: the device's limit.
    workgroup_memory: Option<usize>,
    /// Which family of blockings the wgpu kernels take ([`AttentionLayout::with_blocking`]).
    blocking: TileBlocking,
    /// What a backend uploaded from this layout, per device (`cube_launch.rs`: the mask's buffers, the
    /// parameters of each input shape), kept as long as the layout so each is uploaded once, not per call.
    device_buffers: Mutex<Vec<Box<dyn Any + Send + Sync>>>,
}

impl AttentionLayout {
    /// A checked layout (every group may attend to some present group) with the usual scale `1/sqrt(dim)`.
    pub fn new(mask: GroupMask, head_dim: usize) -> Result<Self> {
        Self::with_scale(mask, 1.0 / (head_dim as f32).sqrt())
    }

    pub fn with_scale(mask: GroupMask, scale: f32) -> Result<Self> {
        mask.check()?;
        let tile_classes = mask.tile_classes();
        let allowed_u32 = mask.allowed.iter().map(|&a| u32::from(a)).collect();
        Ok(AttentionLayout {
            inner: Arc::new(LayoutInner {
                mask,
                scale,
                tile_classes,
                allowed_u32,
                tiles_per_dispatch: DEFAULT_TILES_PER_DISPATCH,
                workgroup_memory: None,
                blocking: TileBlocking::Auto,
                device_buffers: Mutex::new(Vec::new()),
            }),
        })
    }

    /// The same layout with another bound on the tiles one wgpu dispatch walks (default
    /// [`DEFAULT_TILES_PER_DISPATCH`]). A longer walk is split over several dispatches that carry the row
    /// state between them in f32, so the results are the same bits for every bound; a bound of 1 makes the
    /// most dispatches. Flex ignores it. Call it before the layout's first use: it starts a new device cache.
    pub fn with_tiles_per_dispatch(self, tiles: usize) -> Result<Self> {
        if tiles == 0 {
            return Err(KernelError::invalid(
                KERNEL,
                "a dispatch must walk at least one tile",
            ));
        }
        Ok(self.rebuilt(|inner| inner.tiles_per_dispatch = tiles))
    }

    /// The same layout with its wgpu kernels held to at most `bytes` of workgroup memory per workgroup (by
    /// default they fit the device's own limit). Where their preferred blocking needs more, they stage one
    /// tile at a time instead of two (the same bits, one more barrier per tile), then give each invocation
    /// fewer rows. A budget too small for even that makes the first call on wgpu panic, with the bytes the
    /// smallest blocking needs (WebGPU guarantees 16 KiB, which holds every D ≤ 116 without a cap). Flex
    /// ignores it. Call it before the layout's first use: it starts a new device cache.
    pub fn with_workgroup_memory(self, bytes: usize) -> Self {
        self.rebuilt(|inner| inner.workgroup_memory = Some(bytes))
    }

    /// The same layout with its wgpu kernels blocked as `blocking` says (default [`TileBlocking::Auto`]:
    /// split heads with subgroups on a GPU that has them, whole rows on lavapipe). Every family computes the
    /// same results within f32 rounding (the split-heads ones add a row's dot products in another order),
    /// and the split-heads family gives the same bits with and without subgroups. Flex ignores it. Call it
    /// before the layout's first use: it starts a new device cache.
    pub fn with_blocking(self, blocking: TileBlocking) -> Self {
        self.rebuilt(|inner| inner.blocking = blocking)
    }

    /// The family set by [`AttentionLayout::with_blocking`].
    pub fn blocking(&self) -> TileBlocking {
        self.inner.blocking
    }

    /// The cap set by [`AttentionLayout::with_workgroup_memory`], if any.
    pub fn workgroup_memory(&self) -> Option<usize> {
        self.inner.workgroup_memory
    }

    /// A copy of this layout with `change` applied to its options and an empty device cache.
    fn rebuilt(&self, change: impl FnOnce(&mut LayoutInner)) -> Self {
        let inner = &self.inner;
        let mut copy = LayoutInner {
            mask: inner.mask.clone(),
            scale: inner.scale,
            tile_classes: inner.tile_classes.clone(),
            allowed_u32: inner.allowed_u32.clone(),
            tiles_per_dispatch: inner.tiles_per_dispatch,
            workgroup_memory: inner.workgroup_memory,
            blocking: inner.blocking,
            device_buffers: Mutex::new(Vec::new()),
        };
        change(&mut copy);
        AttentionLayout {
            inner: Arc::new(copy),
        }
    }

    /// The bound on the tiles one wgpu dispatch walks.
    pub fn tiles_per_dispatch(&self) -> usize {
        self.inner.tiles_per_dispatch
    }

    /// The value cached under `key` (a device, or a device and a shape), made by `make` on first use.
    pub(crate) fn device_cached<K, V>(&self, key: K, make: impl FnOnce() -> V) -> V
    where
        K: PartialEq + Send + Sync + 'static,
        V: Clone + Send + Sync + 'static,
    {
        let mut entries = self
            .inner
            .device_buffers
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        let found = entries
            .iter()
            .filter_map(|entry| entry.downcast_ref::<(K, V)>())
            .find(|(k, _)| *k == key);
        if let Some((_, value)) = found {
            return value.clone();
        }
        let value = make();
        entries.push(Box::new((key, value.clone())));
        value
    }

    /// How many device-side copies of this layout's data exist (mask buffers per device, parameters per
    /// device and input shape): each was uploaded once.
    pub fn device_uploads(&self) -> usize {
        self.inner
            .device_buffers
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .len()
    }

    pub fn mask(&self) -> &GroupMask {
        &self.inner.mask
    }

    pub fn scale(&self) -> f32 {
        self.inner.scale
    }

    pub fn seq(&self) -> usize {
        self.inner.mask.seq()
    }

    /// Per 16 × 16 score tile: 0 skipped, 1 fully allowed, 2 mixed.
    pub fn tile_classes(&self) -> &[u32] {
        &self.inner.tile_classes
    }

    pub(crate) fn allowed_u32(&self) -> &[u32] {
        &self.inner.allowed_u32
    }

    /// Fraction of the S × S score pairs that are allowed (the FLOP share the kernels compute).
    pub fn allowed_fraction(&self) -> f64 {
        let s = self.seq();
        let allowed = (0..s)
            .flat_map(|i| (0..s).map(move |j| (i, j)))
            .filter(|&(i, j)| self.inner.mask.allows(i, j))
            .count();
        allowed as f64 / (s * s).max(1) as f64
    }

    /// The dense additive bias `[S, S]` of the mask: 0 where allowed, −∞ where forbidden.
    pub fn dense_bias(&self) -> Vec<f32> {
        let s = self.seq();
        (0..s * s)
            .map(|p| {
                if self.inner.mask.allows(p / s, p % s) {
                    0.0
                } else {
                    f32::NEG_INFINITY
                }
            })
            .collect()
    }

    /// Checks `[B, H, S, D]` inputs against the layout (same shape, S = the layout's tokens, D ≤ 128).
    pub fn check_dims(&self, dims: &[[usize; 4]]) -> Result<()> {
        let first = dims[0];
        if let Some(other) = dims.iter().find(|&&d| d != first) {
            return Err(KernelError::invalid(
                KERNEL,
                format!("q, k and v must have one shape, got {first:?} and {other:?}"),
            ));
        }
        let [b, h, s, d] = first;
        if b * h * s * d == 0 {
            return Err(KernelError::invalid(KERNEL, "empty input"));
        }
        if s != self.seq() {
            return Err(KernelError::invalid(
                KERNEL,
                format!(
                    "sequence length {s} but the layout covers {} tokens",
                    self.seq()
                ),
            ));
        }
        if d > MAX_DIM {
            return Err(KernelError::invalid(
                KERNEL,
                format!("head dimension {d} exceeds {MAX_DIM}"),
            ));
        }
        Ok(())
    }
}

/// Fused group-masked softmax attention. q, k, v: `[B, H, S, D]`, all f32 or all f16 (half-precision
/// storage, f32 arithmetic); out and the gradients `[B, H, S, D]` of the same type; lse `[B, H, S]` f32.
#[backend_extension(Cube, Flex, Autodiff)]
pub trait FusedAttentionBackend: Backend {
    /// `softmax(q kᵀ · scale | mask) v`, differentiable in q, k and v.
    fn fused_masked_attention(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        layout: AttentionLayout,
    ) -> FloatTensor<Self> {
        Self::fused_masked_attention_forward(q, k, v, layout).0
    }

    /// The output and the natural-log log-sum-exp of every score row (saved for the backward).
    fn fused_masked_attention_forward(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        layout: AttentionLayout,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);

    /// dq, dk, dv of `sum(out · dout)`, scores recomputed from q, k and the saved lse.
    #[allow(clippy::too_many_arguments)]
    fn fused_masked_attention_backward(
        q: FloatTensor<Self>,
        k: FloatTensor<Self>,
        v: FloatTensor<Self>,
        out: FloatTensor<Self>,
        lse: FloatTensor<Self>,
        dout: FloatTensor<Self>,
        layout: AttentionLayout,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

type Dispatch = burn::backend::Dispatch;

/// The tensors' element type must be one, f32 or f16 (f16: stored in half precision, computed in f32).
fn check_dtypes(dtypes: &[DType]) -> Result<()> {
    let first = dtypes[0];
    if !matches!(first, DType::F32 | DType::F16) {
        return Err(KernelError::invalid(
            KERNEL,
            format!("the inputs must be f32 or f16, got {first:?}"),
        ));
    }
    if let Some(other) = dtypes.iter().find(|&&d| d != first) {
        return Err(KernelError::invalid(
            KERNEL,
            format!("the inputs must share one element type, got {first:?} and {other:?}"),
        ));
    }
    Ok(())
}

/// Differentiable fused masked attention on any device (wgpu: WGSL kernels; CPU: plain Burn ops).
pub fn fused_masked_attention(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    layout: &AttentionLayout,
) -> Result<Tensor<4>> {
    layout.check_dims(&[q.dims(), k.dims(), v.dims()])?;
    check_dtypes(&[q.dtype(), k.dtype(), v.dtype()])?;
    let out = <Dispatch as FusedAttentionBackend>::fused_masked_attention(
        q.into_dispatch(),
        k.into_dispatch(),
        v.into_dispatch(),
        layout.clone(),
    );
    Ok(Tensor::from_dispatch(out))
}

/// The forward alone: `(out [B, H, S, D], lse [B, H, S])`.
pub fn fused_masked_attention_forward(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    layout: &AttentionLayout,
) -> Result<(Tensor<4>, Tensor<3>)> {
    layout.check_dims(&[q.dims(), k.dims(), v.dims()])?;
    check_dtypes(&[q.dtype(), k.dtype(), v.dtype()])?;
    let (out, lse) = <Dispatch as FusedAttentionBackend>::fused_masked_attention_forward(
        q.into_dispatch(),
        k.into_dispatch(),
        v.into_dispatch(),
        layout.clone(),
    );
    Ok((Tensor::from_dispatch(out), Tensor::from_dispatch(lse)))
}

/// The backward alone, from the forward's out and lse: `(dq, dk, dv)`.
#[allow(clippy::too_many_arguments)]
pub fn fused_masked_attention_backward(
    q: Tensor<4>,
    k: Tensor<4>,
    v: Tensor<4>,
    out: Tensor<4>,
    lse: Tensor<3>,
    dout: Tensor<4>,
    layout: &AttentionLayout,
) -> Result<(Tensor<4>, Tensor<4>, Tensor<4>)> {
    layout.check_dims(&[q.dims(), k.dims(), v.dims(), out.dims(), dout.dims()])?;
    check_dtypes(&[q.dtype(), k.dtype(), v.dtype(), out.dtype(), dout.dtype()])?;
    let [b, h, s, _] = q.dims();
    if lse.dims() != [b, h, s] || lse.dtype() != DType::F32 {
        return Err(KernelError::invalid(
            KERNEL,
            "lse must have one f32 value per score row",
        ));
    }
    let (dq, dk, dv) = <Dispatch as FusedAttentionBackend>::fused_masked_attention_backward(
        q.into_dispatch(),
        k.into_dispatch(),
        v.into_dispatch(),
        out.into_dispatch(),
        lse.into_dispatch(),
        dout.into_dispatch(),
        layout.clone(),
    );
    Ok((
        Tensor::from_dispatch(dq),
        Tensor::from_dispatch(dk),
        Tensor::from_dispatch(dv),
    ))
}
