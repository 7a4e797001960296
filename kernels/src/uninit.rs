//! Output buffers the host kernels write without zeroing them first: a zeroed `Vec` is one serial memset
//! of the whole buffer on the calling thread (6 % of a MobileSAM frame at one thread, more at two, where
//! the other core waited for it), and every kernel overwrites all of it anyway.

use std::mem::MaybeUninit;

/// `slots` as initialised floats.
///
/// # Safety
/// Every element of `slots` must have been written.
pub(crate) unsafe fn assume_init(slots: &mut [MaybeUninit<f32>]) -> &mut [f32] {
    // SAFETY: MaybeUninit<f32> has f32's layout, and the caller has written every element.
    unsafe { &mut *(slots as *mut [MaybeUninit<f32>] as *mut [f32]) }
}
