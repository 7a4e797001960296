//! Full reductions that stay correct on every backend. Burn 0.22.1 / cubecl 0.11.3 on lavapipe sums tensors
//! of more than ~2^18 elements wrongly (`sum()` of 1M ones gave 262,132: the dispatch is capped at 65,535
//! workgroups). Reducing rows of at most `ROW` elements first, level by level, keeps every dispatch small and
//! is exact wherever Burn's own `sum_dim` is.

use burn::prelude::*;

/// Elements reduced per row at each level.
const ROW: usize = 1024;

/// The sum of every element, `[1]`.
pub fn sum_all<const D: usize>(x: Tensor<D>) -> Tensor<1> {
    let n = x.shape().num_elements();
    let mut flat: Tensor<1> = x.reshape([n]);
    let mut len = n;
    while len > ROW {
        let rows = len.div_ceil(ROW);
        let padded = rows * ROW;
        if padded != len {
            let zeros = Tensor::<1>::zeros([padded - len], &flat.device());
            flat = Tensor::cat(vec![flat, zeros], 0);
        }
        flat = flat.reshape([rows, ROW]).sum_dim(1).reshape([rows]);
        len = rows;
    }
    flat.sum()
}

/// The mean of every element, `[1]`.
pub fn mean_all<const D: usize>(x: Tensor<D>) -> Tensor<1> {
    let n = x.shape().num_elements().max(1);
    sum_all(x).div_scalar(n as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(device: &Device) {
        for n in [1usize, 1000, 1024, 1025, 1 << 20, (1 << 20) + 7] {
            let ones = Tensor::<2>::ones([n, 1], device);
            let sum = sum_all(ones).into_scalar::<f32>();
            assert_eq!(sum, n as f32, "sum of {n} ones on {device:?}");
        }
        let ramp = Tensor::<1, Int>::arange(0..4096, device)
            .float()
            .reshape([64, 64]);
        assert_eq!(mean_all(ramp).into_scalar::<f32>(), 2047.5);
    }

    #[test]
    fn full_reductions_are_exact_on_the_cpu_backend() {
        check(&Device::flex());
    }

    /// The lavapipe guard: 2^20 elements summed exactly on Burn's wgpu backend (CI runs it on llvmpipe, where
    /// Burn's own single-pass `sum()` is wrong at this size).
    #[test]
    fn full_reductions_are_exact_on_the_wgpu_backend() {
        let device = Device::wgpu(burn::tensor::DeviceKind::DefaultDevice);
        check(&device);
        let direct = Tensor::<1>::ones([1 << 20], &device)
            .sum()
            .into_scalar::<f32>();
        if direct != (1 << 20) as f32 {
            eprintln!("[deltavla tests] Burn's single-pass sum of 2^20 ones on this wgpu device: {direct} (known lavapipe bug; sum_all avoids it)");
        }
    }
}
