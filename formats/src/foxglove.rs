//! Foxglove's message schemas in their protobuf encoding (what the Foxglove SDK and `mcap-protobuf-support`
//! record), for the three the MCAP reader uses. Field numbers, from Foxglove's published `.proto` files:
//!
//! - `foxglove.RawImage`: timestamp 1, width 2 (fixed32), height 3 (fixed32), encoding 4, step 5
//!   (fixed32), data 6, frame_id 7.
//! - `foxglove.CompressedImage`: timestamp 1, data 2, format 3 ("png", "jpeg", …), frame_id 4.
//! - `foxglove.JointStates`: timestamp 1, joints 2 (repeated `foxglove.JointState`: name 1, position 2
//!   (double), velocity 3, acceleration 4, effort 5).

use crate::protobuf_wire::Reader;

type Decoded<T> = Result<T, String>;

fn fixed32(reader: &mut Reader<'_>) -> Decoded<u32> {
    let b = reader.take(4)?;
    Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

fn text(bytes: &[u8], field: &str) -> Decoded<String> {
    String::from_utf8(bytes.to_vec()).map_err(|_| format!("{field} is not UTF-8"))
}

/// `foxglove.RawImage` as packed RGB, and its (height, width).
pub fn raw_image(data: &[u8]) -> Decoded<(Vec<u8>, usize, usize)> {
    let (mut width, mut height, mut step) = (0u32, 0u32, 0u32);
    let mut encoding = String::new();
    let mut pixels: &[u8] = &[];
    let mut reader = Reader::new(data);
    while !reader.done() {
        match reader.key()? {
            (2, 5) => width = fixed32(&mut reader)?,
            (3, 5) => height = fixed32(&mut reader)?,
            (4, 2) => encoding = text(reader.length_delimited()?, "encoding")?,
            (5, 5) => step = fixed32(&mut reader)?,
            (6, 2) => pixels = reader.length_delimited()?,
            (_, wire) => reader.skip(wire)?,
        }
    }
    let (h, w) = (height as usize, width as usize);
    let rgb = crate::pixels::raw_to_rgb(&encoding, pixels, h, w, step as usize)?;
    Ok((rgb, h, w))
}

/// `foxglove.CompressedImage`: its encoded bytes (PNG or JPEG).
pub fn compressed_image(data: &[u8]) -> Decoded<Vec<u8>> {
    let mut image = Vec::new();
    let mut reader = Reader::new(data);
    while !reader.done() {
        match reader.key()? {
            (2, 2) => image = reader.length_delimited()?.to_vec(),
            (_, wire) => reader.skip(wire)?,
        }
    }
    Ok(image)
}

/// `foxglove.JointStates`: each joint's position, in message order.
pub fn joint_positions(data: &[u8]) -> Decoded<Vec<f64>> {
    let mut positions = Vec::new();
    let mut reader = Reader::new(data);
    while !reader.done() {
        match reader.key()? {
            (2, 2) => {
                let mut joint = Reader::new(reader.length_delimited()?);
                // proto3 leaves a zero position out of the message.
                let mut position = 0.0;
                while !joint.done() {
                    match joint.key()? {
                        (2, 1) => {
                            let b = joint.take(8)?;
                            position = f64::from_le_bytes(
                                b.try_into().map_err(|_| "a short double".to_string())?,
                            );
                        }
                        (_, wire) => joint.skip(wire)?,
                    }
                }
                positions.push(position);
            }
            (_, wire) => reader.skip(wire)?,
        }
    }
    Ok(positions)
}
