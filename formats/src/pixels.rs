//! Raw pixel layouts of camera messages, converted to packed RGB.

/// Uncompressed pixels as ROS's `sensor_msgs/Image` and Foxglove's `RawImage` store them (`step` bytes per
/// row, rows top to bottom), converted to packed RGB. Encodings: rgb8, bgr8, rgba8, bgra8 (alpha dropped),
/// mono8 (grey repeated).
pub fn raw_to_rgb(
    encoding: &str,
    pixels: &[u8],
    height: usize,
    width: usize,
    step: usize,
) -> Result<Vec<u8>, String> {
    let channels = match encoding {
        "rgb8" | "bgr8" => 3,
        "rgba8" | "bgra8" => 4,
        "mono8" => 1,
        other => {
            return Err(format!(
                "image encoding '{other}' is not read (rgb8, bgr8, rgba8, bgra8, mono8 are)"
            ))
        }
    };
    let needed = step.saturating_mul(height);
    if height == 0 || width == 0 || step < width * channels || pixels.len() < needed {
        return Err(format!(
            "a {height}×{width} {encoding} image with step {step} needs {} bytes, has {}",
            step.saturating_mul(height),
            pixels.len()
        ));
    }
    let mut rgb = Vec::with_capacity(height * width * 3);
    for row in pixels.chunks(step).take(height) {
        for px in row[..width * channels].chunks_exact(channels) {
            match encoding {
                "rgb8" | "rgba8" => rgb.extend_from_slice(&px[..3]),
                "bgr8" | "bgra8" => rgb.extend_from_slice(&[px[2], px[1], px[0]]),
                _ => rgb.extend_from_slice(&[px[0], px[0], px[0]]),
            }
        }
    }
    Ok(rgb)
}
