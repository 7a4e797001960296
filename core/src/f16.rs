//! IEEE half precision: model labels (depth, semantics) are stored as f16, checkpoints may hold f16 or
//! bf16 tensors. One set of conversions, from the `half` crate (the one arrow's Float16 columns use).

pub use half::f16;

/// `value` rounded to the nearest f16 (ties to even), as its bit pattern.
pub fn f16_bits(value: f32) -> u16 {
    f16::from_f32(value).to_bits()
}

/// The f32 value of an f16 bit pattern (exact, subnormals included).
pub fn f32_from_f16_bits(bits: u16) -> f32 {
    f16::from_bits(bits).to_f32()
}

/// The f32 value of a bfloat16 bit pattern (exact: bf16 is the top half of an f32).
pub fn f32_from_bf16_bits(bits: u16) -> f32 {
    half::bf16::from_bits(bits).to_f32()
}

/// `values` rounded to f16, as little-endian bytes.
pub fn f16_le_bytes(values: &[f32]) -> Vec<u8> {
    values
        .iter()
        .flat_map(|v| f16_bits(*v).to_le_bytes())
        .collect()
}

/// The f16 values of little-endian bytes (a trailing odd byte is ignored).
pub fn f16s_from_le_bytes(bytes: &[u8]) -> impl Iterator<Item = f16> + '_ {
    bytes
        .chunks_exact(2)
        .map(|b| f16::from_bits(u16::from_le_bytes([b[0], b[1]])))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conversions_round_trip_and_round_to_nearest_even() {
        for bits in [0u16, 1, 0x3c00, 0x7bff, 0x8001, 0xfc00, 0x0400, 0x03ff] {
            assert_eq!(f16_bits(f32_from_f16_bits(bits)), bits);
        }
        // The smallest subnormal is 2^-24; 1 + 2^-11 lies halfway between 1 and the next f16: ties to even.
        assert_eq!(f32_from_f16_bits(1), 2f32.powi(-24));
        assert_eq!(f16_bits(1.0 + 2f32.powi(-11)), 0x3c00);
        assert_eq!(f32_from_bf16_bits(0x3f80), 1.0);
        let bytes = f16_le_bytes(&[1.0, -2.0]);
        assert_eq!(bytes, vec![0x00, 0x3c, 0x00, 0xc0]);
        let back: Vec<f32> = f16s_from_le_bytes(&bytes).map(f16::to_f32).collect();
        assert_eq!(back, vec![1.0, -2.0]);
    }
}
